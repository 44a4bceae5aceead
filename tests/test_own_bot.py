"""Your own bot in the arena (docs/own_bot.md): a ``py:`` agent spec plays through evaluate.py
match and bot.py online, is refused where it would run code that arrived over the network, and
a misnamed one is one clear line."""
import asyncio
import json

import pytest

import bot
import evaluate

EXAMPLE = "py:docs/example_bot.py:Expander"


def test_the_example_bot_plays_flobot_through_match(capsys):
    assert evaluate.main(["match", EXAMPLE, "flobot", "--games", "4", "--seed", "1", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["games"] == 4 and out["wins"] + out["draws"] + out["losses"] == 4
    assert out["a"] == EXAMPLE and out["b"] == "flobot"


def test_a_module_spec_names_an_importable_class(tmp_path, monkeypatch, capsys):
    (tmp_path / "my_bots.py").write_text("from flobot import IdleAgent\n\nclass Waiter(IdleAgent):\n    pass\n"
                                         "\nclass NotAnAgent:\n    pass\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert evaluate.main(["match", "py:my_bots:Waiter", "idle", "--games", "2", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["draws"] == 2   # two idle players: draws at the tick cap
    for spec, words in (("py:my_bots:NotAnAgent", "no class NotAnAgent deriving from generals_env.Agent"),
                        ("py:no_such_module:X", "no module no_such_module"),
                        ("py:docs/missing.py:X", "no file docs/missing.py"), ("py:Expander", "write py:FILE.py:CLASS")):
        assert evaluate.main(["match", spec, "idle", "--games", "2"]) == 1
        assert words in capsys.readouterr().err


def test_greedy_applies_only_to_a_conv_policy(tiny_generals_run, capsys):
    for spec in ("greedy:flobot", f"greedy:{EXAMPLE}", f"greedy:random-ens:{tiny_generals_run}",
                 f"greedy:{tiny_generals_run / 'hasp_0.pt'}"):
        assert evaluate.main(["match", spec, "idle", "--games", "2"]) == 1
        assert "greedy: plays a ConvPolicy" in capsys.readouterr().err
    with pytest.raises(ValueError, match="leave out --ray"):
        evaluate.match(EXAMPLE, "idle", 2, 0, ray="local")


def test_the_example_bot_plays_online_and_the_network_cannot_name_code():
    import socketio
    with bot.LocalServer(tick_seconds=0.002, max_ticks=120) as server:
        cfgs = [bot.BotConfig(agent, server=server.url, user_id=f"user{i}", game_id="room", max_game_seconds=60)
                for i, agent in enumerate((EXAMPLE, "flobot"))]
        clients = [bot.BotClient(cfg, log=lambda _: None) for cfg in cfgs]

        async def together():
            return await asyncio.gather(*(c.run() for c in clients), return_exceptions=True)
        results = asyncio.run(together())
        assert [len(r) for r in results] == [1, 1] and len(server.results) == 1
        errors = []

        async def ask_for_code():
            client = socketio.AsyncClient()
            client.on("gio_error", lambda message: errors.append(message))
            await client.connect(server.url)
            await client.emit("join_private", ("other", "person"))
            await client.emit("add_agent", ("other", EXAMPLE))
            await asyncio.sleep(0.5)
            await client.disconnect()
        asyncio.run(ask_for_code())
    assert len(errors) == 1 and "never taken over the network" in errors[0]
    assert len(server.results) == 1   # no game started for it
