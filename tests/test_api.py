"""The public API: every exported name resolves, is documented, and is listed in the docs."""

from pathlib import Path

import pytest

import jaxdem as jd

DOCS = "\n".join(p.read_text() for p in (Path(__file__).parent.parent / "docs").glob("*.md"))
README = (Path(__file__).parent.parent / "README.md").read_text()


@pytest.mark.parametrize("name", jd.__all__)
def test_public_name_has_a_docstring(name):
    obj = getattr(jd, name)
    assert (obj.__doc__ or "").strip(), f"jaxdem.{name} has no docstring"


@pytest.mark.parametrize("name", jd.__all__)
def test_public_name_is_mentioned_in_the_docs(name):
    assert name in DOCS or name in README, f"jaxdem.{name} is not documented in docs/ or README"


def test_unknown_name_is_an_attribute_error():
    with pytest.raises(AttributeError, match="no attribute"):
        jd.does_not_exist  # noqa: B018


def test_shapes_are_a_public_submodule_that_needs_no_jax():
    """``jd.shapes`` is ``jaxdem.shapes`` (NumPy only): docs/api.md's example runs."""
    import subprocess
    import sys

    code = (
        "import sys, jaxdem as jd; from jaxdem import shapes; assert shapes is jd.shapes; "
        "x = jd.shapes.tetrahedron(0.005).place([0, 0, 0.1], [1, 0, 0, 0]); "
        "assert x.shape == (4, 3); print('jax' in sys.modules)"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False", out
    assert "jd.shapes.tetrahedron(0.005).place([0, 0, 0.1], [1, 0, 0, 0])" in DOCS


def test_type_checking_block_imports_every_exported_name():
    """IDEs, type checkers and the API reference (griffe) read the names from it."""
    import ast

    tree = ast.parse(Path(jd.__file__).read_text())
    blocks = [n for n in tree.body if isinstance(n, ast.If)]
    block = next(n for n in blocks if "TYPE_CHECKING" in ast.unparse(n.test))
    imported = {a.name for n in ast.walk(block) if isinstance(n, ast.ImportFrom) for a in n.names}
    assert set(jd.__all__) <= imported, sorted(set(jd.__all__) - imported)


def test_every_public_name_is_in_the_api_reference():
    reference = (Path(__file__).parent.parent / "docs" / "reference.md").read_text()
    missing = [n for n in jd.__all__ if f"::: jaxdem.{n}\n" not in reference]
    assert not missing, f"add to docs/reference.md: {missing}"


OLD_CREATE_KEYWORDS = {
    # old keyword and value -> the object create builds from it
    "friction": ("reset", "model", {"friction": "reset"}),
    "rolling": (True, "model", {"rolling": True}),
    "twisting": (True, "model", {"twisting": True}),
    "clip_attractive": (True, "model", {"clip_attractive": True}),
    "onset": ("step", "model", {"onset": "step"}),
    "neighbor_backend": ("brute", "neighbors", {"backend": "brute"}),
    "capacity": (12, "neighbors", {"capacity": 12}),
    "skin": (3e-4, "neighbors", {"skin": 3e-4}),
}


def _two_spheres(**kwargs):
    mat = jd.Material(k_n=1e3, e_n=0.5, mu_s=0.5, e_t=0.5)
    pos = [[0.0, 0.0, 0.0], [2.1e-3, 0.0, 0.0]]
    return jd.Simulation.create(pos, 1e-3, density=2500.0, material=mat, dt=1e-5, **kwargs)


@pytest.mark.parametrize("old", sorted(OLD_CREATE_KEYWORDS))
def test_old_create_keywords_still_work_and_warn(old):
    """Each flattened keyword of earlier versions builds what its object builds, and warns
    with the replacement spelled out."""
    value, new, fields = OLD_CREATE_KEYWORDS[old]
    cls = jd.ContactModel if new == "model" else jd.NeighborSearch
    with pytest.warns(DeprecationWarning, match=rf"create\({old}=.*pass {new}=jd\.{cls.__name__}"):
        legacy = _two_spheres(**{old: value})
    current = _two_spheres(**{new: cls(**fields)})
    assert legacy.system == current.system


def test_create_refuses_an_object_and_its_old_keywords_together():
    with pytest.raises(jd.InputError, match="both neighbors= and the old keywords skin="):
        _two_spheres(neighbors=jd.NeighborSearch(), skin=1e-4)


def test_create_refuses_an_unknown_keyword_as_python_does():
    with pytest.raises(TypeError, match="unexpected keyword argument 'frition'"):
        _two_spheres(frition="reset")
