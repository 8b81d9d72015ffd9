"""Nothing in an input file is executed or unpickled (issue 8): a static check of the package source."""

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parent.parent / "optikit"


def _calls(tree):
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            if isinstance(f, ast.Name):
                yield f.id, node
            elif isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name):
                yield f"{f.value.id}.{f.attr}", node


def test_no_eval_exec_pickle_or_unsafe_yaml():
    banned = {"eval", "exec", "compile", "__import__", "pickle.load", "pickle.loads", "marshal.loads",
              "yaml.load", "dill.load", "cloudpickle.load", "np.load", "numpy.load", "pd.read_pickle"}
    found = []
    for path in PACKAGE.rglob("*.py"):
        tree = ast.parse(path.read_text(), filename=str(path))
        for name, node in _calls(tree):
            if name in banned:
                found.append(f"{path.relative_to(PACKAGE)}:{node.lineno}: {name}")
        for node in ast.walk(tree):
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                mods = [a.name for a in node.names] if isinstance(node, ast.Import) else [node.module or ""]
                found += [f"{path.relative_to(PACKAGE)}:{node.lineno}: import {m}" for m in mods
                          if m.split(".")[0] in ("pickle", "dill", "cloudpickle", "marshal", "shelve")]
    assert found == []
