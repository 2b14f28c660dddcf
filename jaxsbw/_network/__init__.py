"""The road-feel network: the MLP, its file format and the real-time controller that runs it."""
