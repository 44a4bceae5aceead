import json

import pytest
import torch

import csp
import generals_env
import nets
import ppo

TINY_SUB_POLICIES = 3


@pytest.fixture(scope="session")
def tiny_generals_run(tmp_path_factory):
    """A generals run directory as evaluate.py reads it, made in well under a second with no
    training: csp_0..csp_2.pt and bc.pt (randomly initialised tiny ConvPolicies on the classic
    planes), hasp_0.pt (a MetaPolicy over the three csp_<i>.pt, naming them and their digests as
    hasp.py's checkpoints do) and a manifest.json whose members name them, which is what
    ``random-ens:DIR`` reads. Tests read it and never change it."""
    run_dir = tmp_path_factory.mktemp("generals_tiny")
    subs = [f"csp_{i}.pt" for i in range(TINY_SUB_POLICIES)]
    for seed, name in enumerate([*subs, "bc.pt"]):
        torch.manual_seed(seed)
        net = nets.ConvPolicy(generals_env.N_CHANNELS, channels=4, n_shared=1, n_head=0)
        nets.save_checkpoint(run_dir / name, net, dict(seed=seed))
    torch.manual_seed(10)
    meta = nets.MetaPolicy(generals_env.N_CHANNELS, TINY_SUB_POLICIES, channels=4, n_layers=1)
    nets.save_checkpoint(run_dir / "hasp_0.pt", meta, dict(
        seed=10, interval=1, sub_policies=subs, sub_policy_sha256=[nets.file_digest(run_dir / f) for f in subs]))
    members = dict(bc="bc.pt", sub_policies=subs, hasp=["hasp_0.pt"])
    (run_dir / "manifest.json").write_text(json.dumps(dict(members=members), indent=1))
    return run_dir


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


@pytest.fixture
def ppo_killed_in_iteration_3(monkeypatch):
    """ppo.train as if the command were interrupted (Ctrl-C) in its third iteration, with a resume
    state saved after every iteration; yields the real ppo.train, to put back for the rerun."""
    import pipeline
    monkeypatch.setattr(pipeline, "RESUME_EVERY", 1)
    original = ppo.train

    def killed(*a, on_iteration=None, **k):
        def hook(row, net, optimizer):
            if row["iteration"] == 3:
                raise KeyboardInterrupt
            return on_iteration(row, net, optimizer)
        return original(*a, on_iteration=hook, **k)
    monkeypatch.setattr(ppo, "train", killed)
    yield original
