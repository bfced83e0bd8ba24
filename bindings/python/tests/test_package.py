"""The installed package ships typed stubs that match the native module."""

import ast
import importlib.util
import pathlib

import occlude


def package_dir():
    return pathlib.Path(importlib.util.find_spec("occlude").origin).parent


def test_stub_and_marker_installed():
    d = package_dir()
    assert (d / "py.typed").is_file()
    stub = d / "__init__.pyi"
    tree = ast.parse(stub.read_text())  # the stub is valid Python
    classes = {n.name: n for n in tree.body if isinstance(n, ast.ClassDef)}
    for name in occlude.__all__:
        if name != "__version__":
            assert name in classes, f"{name} missing from the stub"
            assert hasattr(occlude, name)
    stubbed = {n.name for n in classes["Reconstruction"].body if isinstance(n, ast.FunctionDef)}
    public = {n for n in dir(occlude.Reconstruction) if not n.startswith("_")}
    assert public == stubbed - {"__init__"}, public ^ (stubbed - {"__init__"})


def test_engine_stubs_match_the_classes():
    tree = ast.parse((package_dir() / "__init__.pyi").read_text())
    classes = {n.name: n for n in tree.body if isinstance(n, ast.ClassDef)}
    for name in ("Engine", "MeshEvent"):
        body = classes[name].body
        stubbed = {n.name for n in body if isinstance(n, ast.FunctionDef)}
        stubbed |= {n.target.id for n in body if isinstance(n, ast.AnnAssign)}
        public = {n for n in dir(getattr(occlude, name)) if not n.startswith("_")}
        dunders = {"__init__", "__enter__", "__exit__"}
        assert public == stubbed - dunders, (name, public ^ (stubbed - dunders))


def test_stub_signature_matches_defaults():
    tree = ast.parse((package_dir() / "__init__.pyi").read_text())
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Reconstruction")
    init = next(n for n in cls.body if isinstance(n, ast.FunctionDef) and n.name == "__init__")
    stubbed = {a.arg: ast.literal_eval(d) for a, d in zip(init.args.kwonlyargs, init.args.kw_defaults)}
    actual = occlude.Reconstruction().config()
    assert stubbed.keys() == actual.keys()
    for k, v in actual.items():
        if v is None or isinstance(v, str):
            assert stubbed[k] == v, k
        else:
            assert abs(stubbed[k] - v) < 1e-6, k


def test_version():
    assert occlude.__version__.count(".") == 2
