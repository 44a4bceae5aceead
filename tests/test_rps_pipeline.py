"""csp.py -> hasp.py -> plots.py for --game rps on a tiny budget, checking every artefact."""
import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import csp  # noqa: E402
import hasp  # noqa: E402
import plots  # noqa: E402
import ppo  # noqa: E402
import rps_env  # noqa: E402

TINY = ["--n-subpolicies", "3", "--selfplay-seeds", "2", "--iterations", "3", "--n-envs", "16", "--no-progress"]


@pytest.fixture(autouse=True)
def restore_threads():
    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.mark.slow
def test_rps_pipeline_end_to_end(tmp_path, capsys):
    run = ["--run-dir", str(tmp_path)]
    assert csp.main(["--game", "rps", *run, *TINY]) == 0
    for name in ("csp_0", "csp_1", "csp_2", "selfplay_0", "selfplay_1"):
        net, metadata = ppo.load_checkpoint(tmp_path / f"{name}.pt")
        assert metadata["config"]["n_subpolicies"] == 3
        if name != "csp_0":
            assert type(net).__name__ == "SymmetricPolicy" and metadata["iterations"] == 3
            assert len((tmp_path / "logs" / f"{name}.csv").read_text().splitlines()) == 4
    assert type(ppo.load_checkpoint(tmp_path / "csp_0.pt")[0]).__name__ == "TablePolicy"

    stamp = (tmp_path / "csp_2.pt").stat().st_mtime_ns
    assert csp.main(["--game", "rps", *run, *TINY]) == 0  # a rerun keeps matching checkpoints
    assert (tmp_path / "csp_2.pt").stat().st_mtime_ns == stamp and "kept from last run" in capsys.readouterr().out

    assert hasp.main(["--game", "rps", *run]) == 0
    results = json.loads((tmp_path / "results.json").read_text())
    assert set(results) == {"agents", "mixture", "payoff"}
    assert set(results["agents"]) == {"HASP", "Random", "Self-Play seed 0", "Self-Play seed 1"}
    assert len(results["mixture"]) == 3 and np.isclose(sum(results["mixture"]), 1.0)
    payoff = np.asarray(results["payoff"])
    assert payoff.shape == (3, 3) and np.allclose(payoff, -payoff.T)
    for agent in results["agents"].values():
        assert set(agent) == {"policy_table", "winrate", "exploitability"}
        table = rps_env.PolicyTable.from_json(agent["policy_table"])  # validates shapes and sums
        assert list(agent["winrate"]) == ["R", "P", "S", "repeat", "c", "c2", "c3", "c4"]
        assert all(0.0 <= v <= 1.0 for v in agent["winrate"].values())
        assert agent["exploitability"] == pytest.approx(rps_env.exploitability(table))
    # HASP's exploitability is at most that of its best sub-policy mixture: no sub-policy beats it
    hasp_table = rps_env.PolicyTable.from_json(results["agents"]["HASP"]["policy_table"])
    for i in range(3):
        sub = rps_env.network_table(ppo.load_checkpoint(tmp_path / f"csp_{i}.pt")[0])
        assert rps_env.expected_reward(sub, hasp_table) <= 1e-6

    assert plots.main(["--game", "rps", *run]) == 0
    text = (tmp_path / "tables.md").read_text()
    assert "Table 1" in text and "Table 2" in text and "HASP (ours)" in text and "HASP (paper)" in text
    for png in ("tsne.png", "payoff.png"):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(tmp_path.glob(".*.tmp"))


def test_cli_errors_are_clean_messages(tmp_path, capsys):
    assert csp.main(["--game", "generals", "--n-subpolicies", "2", "--run-dir", str(tmp_path)]) == 1
    assert "--n-subpolicies >= 3" in capsys.readouterr().err
    assert hasp.main(["--game", "rps", "--run-dir", str(tmp_path)]) == 1
    assert "run python csp.py --game rps first" in capsys.readouterr().err
    assert plots.main(["--game", "rps", "--run-dir", str(tmp_path)]) == 1
    assert "results.json does not exist" in capsys.readouterr().err
    (tmp_path / "csp_0.pt").write_bytes(b"not a checkpoint")
    assert hasp.main(["--game", "rps", "--run-dir", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert "csp_0.pt" in err and "corrupt" in err
    assert csp.main(["--game", "rps", "--n-subpolicies", "1", "--run-dir", str(tmp_path)]) == 1
    assert "--n-subpolicies >= 2" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        csp.main(["--game", "rps", "--iterations", "many"])
