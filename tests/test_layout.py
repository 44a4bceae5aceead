"""The shape of the house: which module may import which. The stages (csp.py, hasp.py, plots.py,
learner.py) import the library, pipeline.py and evaluate.py, never each other; no module of the
project imports one that imports it back; every top-level file says in its first docstring what
it owns."""
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
MODULES = {p.stem: p for p in ROOT.glob("*.py")}
STAGES = {"csp", "hasp", "plots", "learner"}


def imports(path: Path) -> set[str]:
    """The project's modules that ``path`` imports anywhere in it (a function's import counts too),
    but itself (``if __name__ == "__main__"`` may import the module by its name)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            found.add(node.module.split(".")[0])
    return (found & set(MODULES)) - {path.stem}


GRAPH = {name: imports(path) for name, path in MODULES.items()}


def test_no_stage_imports_another_stage():
    crossings = {stage: sorted(GRAPH[stage] & STAGES) for stage in STAGES if GRAPH[stage] & STAGES}
    assert crossings == {}


def test_the_library_imports_no_stage():
    library = set(MODULES) - STAGES
    assert {name: sorted(GRAPH[name] & STAGES) for name in library if GRAPH[name] & STAGES} == {}


def test_no_import_circle():
    def reaches(start: str) -> set[str]:
        seen, todo = set(), list(GRAPH[start])
        while todo:
            name = todo.pop()
            if name not in seen:
                seen.add(name)
                todo += GRAPH[name]
        return seen
    assert sorted(name for name in MODULES if name in reaches(name)) == []


def test_the_layers_are_as_the_docstrings_say():
    """The environments import nothing of the project but each other's lower layers; nets.py no
    learning code; pipeline.py not the evaluation harness."""
    assert GRAPH["maps"] == set() and GRAPH["render"] == {"maps"} and GRAPH["options"] == set()
    assert GRAPH["generals_env"] == {"maps", "render"}
    assert GRAPH["nets"] <= {"generals_env", "rps_env"}
    assert GRAPH["ppo"] <= {"generals_env", "rps_env", "nets", "options"}
    assert "evaluate" not in GRAPH["pipeline"]


def test_every_top_level_file_opens_with_a_docstring():
    assert [name for name, path in MODULES.items() if not ast.get_docstring(ast.parse(path.read_text()))] == []
