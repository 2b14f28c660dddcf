"""Every public callable of jaxsbw carries a docstring of its own."""

import inspect

import jaxsbw

PUBLIC = sorted(name for name in dir(jaxsbw) if not name.startswith("_"))


def _own_doc(obj):
    doc = obj.__doc__
    if inspect.isclass(obj):
        # A class without a docstring inherits none in __doc__, but equinox/dataclass may
        # synthesise a signature-like one; require prose.
        if doc is None or doc.startswith(obj.__name__ + "("):
            return None
    return doc


def test_every_public_callable_has_a_docstring():
    missing = [
        name
        for name in PUBLIC
        if (inspect.isclass(getattr(jaxsbw, name)) or inspect.isfunction(getattr(jaxsbw, name)))
        and len((_own_doc(getattr(jaxsbw, name)) or "").strip()) < 20
    ]
    assert not missing, f"public names without a docstring: {missing}"


def test_public_functions_document_their_arguments_or_units():
    # A function taking arguments says what they are: an **Arguments:** section, or at
    # least a unit in brackets or parentheses in its text.
    vague = []
    for name in PUBLIC:
        obj = getattr(jaxsbw, name)
        if inspect.isfunction(obj) and inspect.signature(obj).parameters:
            doc = obj.__doc__ or ""
            if "**Arguments:**" not in doc and not any(u in doc for u in ("(s)", "(m)", "(rad", "(N", "(A", "[", "`")):
                vague.append(name)
    assert not vague, f"public functions whose docstring does not describe their arguments: {vague}"


def test_the_module_lists_what_it_exports():
    assert {"simulate", "simulate_surfaces", "paper_params", "SURFACES", "Trajectory"} <= set(PUBLIC)
