"""Reporting: plots and the reproduction of the paper's tables and figures."""
