import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import csp  # noqa: E402


@pytest.fixture(scope="session")
def quick_generals_run(tmp_path_factory):
    """The generals pipeline of csp.py with --quick budgets, run once for the whole session."""
    run_dir = tmp_path_factory.mktemp("generals_quick")
    assert csp.main(["--game", "generals", "--quick", "--no-progress", "--run-dir", str(run_dir)]) == 0
    return run_dir


@pytest.fixture
def one_thread():
    """Torch on one thread for the test (tiny nets: more threads only add contention)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def pytest_collection_modifyitems(items):
    """Tests on the --quick pipeline's artefacts are slow: the fixture alone trains a whole run."""
    for item in items:
        if "quick_generals_run" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.slow)
