"""The bot-API client and the local server: diff patching against the rules' worked examples, the
views rebuilt from the API against the engine's planes, full games through the real protocol on
the loopback address, bad servers, and the terminal game."""
import asyncio
import json
import shutil
import subprocess
import time
import sys
from pathlib import Path

import numpy as np
import pytest

import bot
import evaluate
import flobot
import generals_env
import render
import replays

pytest.importorskip("socketio")
pytest.importorskip("aiohttp")


# --------------------------------------------------------------------------- the arrays


def test_patch_follows_the_worked_examples_of_the_rules():
    assert bot.patch([0, 0], [1, 1, 3]) == [0, 3]
    assert bot.patch([0, 0], [0, 1, 2, 1]) == [2, 0]
    assert bot.patch([], [0, 3, 7, 8, 9]) == [7, 8, 9]
    assert bot.patch([1, 2, 3], [2]) == [1, 2]   # what is not copied is dropped


def test_make_diff_round_trips_and_is_compact():
    rng = np.random.default_rng(0)
    for _ in range(300):
        old = rng.integers(-3, 4, size=rng.integers(0, 30)).tolist()
        new = old[:] if rng.random() < 0.3 else rng.integers(-3, 4, size=rng.integers(0, 30)).tolist()
        for i in rng.choice(len(new), size=min(len(new), 3), replace=False) if new else []:
            new[i] = int(rng.integers(-3, 4))
        diff = bot.make_diff(old, new)
        assert bot.patch(old, diff) == new
    assert bot.make_diff([5, 6, 7], [5, 6, 7]) == [3]
    assert bot.make_diff([5, 6, 7], [5, 0, 7]) == [1, 1, 0, 1]


@pytest.mark.parametrize("old, diff, words", [
    ([0, 0], [3], "keeps 3"), ([0, 0], [0, 2, 1], "carries 1"), ([0], "oops", "flat list"),
    ([0], [0, 1, [2]], "flat list"), ([0, 0], [-1], "keeps -1")])
def test_patch_refuses_a_malformed_diff_by_name(old, diff, words):
    with pytest.raises(bot.ProtocolError, match=words):
        bot.patch(old, diff)


def update_payload(env, player, last_map=(), last_cities=()):
    view = env.api_view(0, player)
    return view, dict(turn=view["turn"], map_diff=bot.make_diff(list(last_map), bot.encode_map(view)),
                      cities_diff=bot.make_diff(list(last_cities), view["cities"]), generals=view["generals"],
                      scores=view["scores"], attackIndex=0)


def test_client_game_rebuilds_the_engines_view_and_names_what_is_wrong():
    env = generals_env.GeneralsEnv(1, seed=3, autoreset=False)
    env.reset()
    view, payload = update_payload(env, 0)
    game = bot.ClientGame(0, 2)
    assert game.update(payload) == view
    bad = [(dict(payload, turn=0), "after turn 0"),
           (dict(payload, turn=1, map_diff=[0, 3, 12, 12, 5]), "needs 290 entries"),
           (dict(payload, turn=1, generals=[1]), "generals must list"),
           (dict(payload, turn=1, scores=[{"total": 1}]), "scores must hold"),
           ({k: v for k, v in payload.items() if k != "map_diff"} | dict(turn=1), "lacks map_diff")]
    for data, words in bad:
        with pytest.raises(bot.ProtocolError, match=words):
            game.update(data)
    lookout = list(game.map)
    lookout[2 + 144] = -5
    with pytest.raises(bot.ProtocolError, match="lookout"):
        bot.ClientGame(0, 2).update(dict(payload, map_diff=[0, len(lookout), *lookout]))


def test_game_start_must_be_a_classic_game():
    assert bot.classic_game_start(dict(playerIndex=1, usernames=["a", "b"], swamps=[], options={})) == (1, 2)
    for start, words in ((dict(playerIndex=0, usernames=["a", "b"], swamps=[5]), "swamps"),
                         (dict(playerIndex=0, usernames=["a", "b"], options=dict(modifiers=[1])), "modifiers"),
                         (dict(playerIndex=2, usernames=["a", "b"]), "player 2 of 2"), ([], "playerIndex")):
        with pytest.raises(bot.ProtocolError, match=words):
            bot.classic_game_start(start)


# --------------------------------------------------------------------------- views -> planes


@pytest.mark.parametrize("memory", [False, True])
def test_view_env_gives_the_engines_planes_from_the_api_views(memory):
    """Random and FloBot games: each tick, the player's planes rebuilt from its bot-API view (and
    its executed moves) equal the engine's, plane by plane and tile by tile; the action mask is the
    engine's except for moves into fogged obstacles, which the view cannot tell from mountains."""
    env = generals_env.GeneralsEnv(4, seed=11, autoreset=False, max_ticks=250, memory=memory)
    obs, info = env.reset()
    views = [bot.ViewEnv(env.height, env.width, 2, p, memory) for _ in range(4) for p in (0, 1)]
    movers = [flobot.FloBotAgent(4, 0), flobot.RandomAgent(4, 1, seed=2)]
    executed = [None] * 8
    checked = 0
    while info["active"].any():
        for e in np.flatnonzero(info["active"]):
            for p in (0, 1):
                rebuilt, rebuilt_info = views[2 * e + p].load(env.api_view(e, p), executed[2 * e + p])
                np.testing.assert_array_equal(rebuilt[0, p], obs[e, p])
                mask, true_mask = rebuilt_info["action_mask"][0, p], info["action_mask"][e, p]
                assert not (mask & ~true_mask).any()
                for a in np.flatnonzero(true_mask & ~mask):
                    end = bot.move_of(a, env.height, env.width)[1]
                    assert not env.visible(e, p).reshape(-1)[end] and env.kind[e].reshape(-1)[end] == generals_env.CITY
                checked += 1
        actions = np.full((4, 2), env.pass_action, dtype=np.int64)
        for agent in movers:
            agent.place(agent.act(env, obs, info["action_mask"], info["active"]), actions)
        was_active = info["active"]
        obs, _, _, _, info = env.step(actions)
        for e in range(4):
            for p in (0, 1):
                moved = was_active[e] and actions[e, p] != env.pass_action and info["illegal"][e, p] == 0
                executed[2 * e + p] = int(actions[e, p]) if moved else None
    assert checked > 500


def test_move_and_action_encodings_agree():
    for action in range(generals_env.n_actions(5, 7) - 1):
        move = bot.move_of(action, 5, 7)
        row, col, direction, half = generals_env.decode_action(action, 5, 7)
        rr, cc = row + generals_env.DIRECTION_ROW[direction], col + generals_env.DIRECTION_COL[direction]
        if 0 <= rr < 5 and 0 <= cc < 7:
            assert generals_env.tile_move_action(*move, 5, 7) == action
    assert bot.move_of(generals_env.pass_action(5, 7), 5, 7) is None
    assert generals_env.tile_move_action(0, 8, False, 5, 7) is None       # not a neighbour
    assert generals_env.tile_move_action(6, 7, False, 5, 7) is None       # the end of one row is not next to the next row's start
    assert generals_env.tile_move_action("0", 1, False, 5, 7) is None


# --------------------------------------------------------------------------- through the protocol


def play_clients(configs):
    clients = [bot.BotClient(cfg, log=lambda _: None) for cfg in configs]

    async def together():
        return await asyncio.gather(*(c.run() for c in clients), return_exceptions=True)
    return clients, asyncio.run(together())


def test_two_clients_play_a_full_game_and_see_the_engines_views():
    with bot.LocalServer(tick_seconds=0.005, max_ticks=300, record=True) as server:
        cfgs = [bot.BotConfig(agent, server=server.url, user_id=f"user{i}", game_id="room", max_game_seconds=60)
                for i, agent in enumerate(("flobot", "random"))]
        clients, results = play_clients(cfgs)
        (game,) = server.results
    assert [len(r) for r in results] == [1, 1]
    outcomes = sorted(r[0]["result"] for r in results)
    by_seat = {client.player: r[0] for client, r in zip(clients, results)}
    if game["winner"] < 0:
        assert outcomes == ["draw", "draw"] and game["turns"] == 300
        assert [r["turns"] for r in by_seat.values()] == [300, 300]   # the last tick's update reached both
    else:
        assert outcomes == ["lost", "won"] and by_seat[game["winner"]]["result"] == "won"
        assert by_seat[1 - game["winner"]]["killer"] == game["winner"]
        assert by_seat[game["winner"]]["turns"] == game["turns"]   # client and server count the same ticks
        assert by_seat[1 - game["winner"]]["turns"] == game["turns"]   # the loser saw the tick it lost on too
    assert sorted(client.player for client in clients) == [0, 1]
    for client in clients:
        sent = server.views[("room", client.player)]
        assert len(sent) > 20 and client.views == sent   # the patched map is the engine's view every tick


def test_the_1v1_queue_pairs_two_bots():
    with bot.LocalServer(tick_seconds=0.002, max_ticks=60) as server:
        cfgs = [bot.BotConfig("random", server=server.url, user_id=f"u{i}", queue="1v1", max_game_seconds=60)
                for i in range(2)]
        _, results = play_clients(cfgs)
        assert [r[0]["result"] for r in results] == ["draw", "draw"] and server.results[0]["turns"] == 60


def test_a_malformed_update_is_a_clear_error_and_the_client_leaves():
    def corrupt(game_id, player, payload):
        return dict(payload, map_diff=[10 ** 6]) if player == 0 and payload["turn"] == 3 else payload
    with bot.LocalServer(tick_seconds=0.005, max_ticks=200, tamper=corrupt) as server:
        cfgs = [bot.BotConfig("random", server=server.url, user_id=f"u{i}", game_id="g", max_game_seconds=30)
                for i in range(2)]
        clients, results = play_clients(cfgs)
        bad, good = (r for _, r in sorted(zip((c.player for c in clients), results), key=lambda x: x[0]))
        assert isinstance(bad, bot.ProtocolError) and "turn 3" in str(bad) and "keeps 1000000" in str(bad)
        assert good[0]["result"] == "won"   # the other player is left alone, and wins


def test_a_dropped_connection_is_a_clear_error():
    def drop(game_id, player, payload):
        return None if player == 1 and payload["turn"] == 5 else payload
    with bot.LocalServer(tick_seconds=0.005, max_ticks=200, tamper=drop) as server:
        cfgs = [bot.BotConfig("idle", server=server.url, user_id=f"u{i}", game_id="g", max_game_seconds=30)
                for i in range(2)]
        clients, results = play_clients(cfgs)
        good, dropped = (r for _, r in sorted(zip((c.player for c in clients), results), key=lambda x: x[0]))
        assert isinstance(dropped, ConnectionError) and "lost the connection" in str(dropped)
        assert good[0]["result"] == "won"


def test_waits_are_bounded_and_bad_settings_are_named():
    with bot.LocalServer(tick_seconds=0.005) as server:   # nobody else joins: the game never starts
        cfg = bot.BotConfig("random", server=server.url, user_id="u", game_id="alone", start_seconds=0.5)
        _, (error,) = play_clients([cfg])
        assert isinstance(error, TimeoutError) and "game_start" in str(error)
    cfg = bot.BotConfig("random", server="http://127.0.0.1:9", user_id="u", game_id="g", connect_attempts=1)
    _, (error,) = play_clients([cfg])
    assert isinstance(error, ConnectionError) and "could not connect" in str(error)
    with pytest.raises(ValueError, match="GENERALS_USER_ID"):
        bot.BotConfig("random", user_id="", game_id="g").check()
    with pytest.raises(ValueError, match="GENERALS_GAME_ID"):
        bot.BotConfig("random", user_id="u", game_id="").check()
    with pytest.raises(ValueError, match="unknown agent"):
        bot.BotClient(bot.BotConfig("nobody", user_id="u", game_id="g"))


# --------------------------------------------------------------------------- the terminal game


def scripted(lines, prompts=None):
    it = iter(lines)

    def read(prompt):
        if prompts is not None:
            prompts.append(prompt)
        return next(it)
    return read


def test_a_person_plays_in_the_terminal():
    env = evaluate.maps(1, 4, 0, 400)
    env.reset()
    general = int(np.flatnonzero(env.kind[0].reshape(-1) == generals_env.GENERAL)[0])
    seat = int(env.owner[0].reshape(-1)[general])
    row, col = divmod(general, env.width)
    kind = env.kind[0]
    direction = next(name for name, (dr, dc) in (("down", (1, 0)), ("up", (-1, 0)), ("left", (0, -1)),
                                                 ("right", (0, 1)))
                     if 0 <= row + dr < env.height and 0 <= col + dc < env.width
                     and kind[row + dr, col + dc] != generals_env.MOUNTAIN)
    tile = f"{chr(ord('a') + col)}{row + 1}"
    out = []
    lines = ["zz", f"{tile} sideways", "", "", f"{tile} {direction}", f"{tile} {direction} half"] + [""] * 100
    result = bot.play_terminal("idle", seat=seat, seed=4, max_ticks=30, read=scripted(lines), write=out.append)
    text = "\n".join(out)
    assert "cannot read 'zz'" in text and "unknown direction 'sideways'" in text
    assert result["typed"] == 2 and result["carried_out"] == 1   # the half move had a 1-army general left
    assert result["winner"] == -1 and "a draw at the tick cap" in text and "you (" in text


def test_resigning_ends_the_terminal_game():
    out = []
    result = bot.play_terminal("flobot", seat=1, seed=0, read=scripted(["", "q"]), write=out.append)
    assert result["winner"] == 0 and result["ticks"] == 1 and out[-1] == "you resigned"
    with pytest.raises(ValueError, match="seat"):
        bot.play_terminal("idle", seat=2, read=scripted([]))


def test_play_directions_are_words_or_their_first_letters():
    width = height = 12
    for typed, direction in (("c4 d", generals_env.DOWN), ("c4 down", generals_env.DOWN), ("c4 u", generals_env.UP),
                             ("c4 r", generals_env.RIGHT), ("c4 l", generals_env.LEFT)):
        assert bot.parse_move(typed, height, width) == generals_env.encode_action(3, 2, direction, False, width)
    assert bot.parse_move("j7 d half", height, width) == generals_env.encode_action(6, 9, generals_env.DOWN, True,
                                                                                     width)
    for wasd in ("w", "a", "s"):
        with pytest.raises(ValueError, match="u, d, l, r"):
            bot.parse_move(f"c4 {wasd}", height, width)
    assert "u/d/l/r" in bot.PLAY_HELP


def test_serve_names_a_bad_or_taken_port_in_one_line(capsys):
    assert bot.main(["serve", "--port", "99999"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "port must be 0-65535" in err and "99999" in err
    with bot.LocalServer() as server:
        assert bot.main(["serve", "--port", str(server.port)]) == 1
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and f"cannot serve on 127.0.0.1:{server.port}" in err


def test_the_server_logs_joins_starts_and_results():
    lines = []
    with bot.LocalServer(tick_seconds=0.002, max_ticks=40, log=lines.append) as server:
        cfgs = [bot.BotConfig("random", server=server.url, user_id=f"u{i}", game_id="room", max_game_seconds=60)
                for i in range(2)]
        play_clients(cfgs)
    assert any("u0 joined room room" in line for line in lines)
    assert any("game room started" in line and "u0" in line and "u1" in line for line in lines)
    assert any("game room ended at tick 40 (turn 20): a draw" in line for line in lines)


def test_serve_stops_cleanly_on_sigterm(tmp_path):
    import signal
    import socket
    import subprocess
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, str(Path(bot.__file__)), "serve", "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = proc.stdout.readline()
    assert f"serving the bot API on http://127.0.0.1:{port}" in first
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0 and out.strip() == "server stopped" and err == ""


def test_the_terminal_board_says_who_is_who_and_keeps_its_cells_apart():
    out, prompts = [], []
    bot.play_terminal("idle", seat=1, seed=4, max_ticks=3, read=scripted([""] * 10, prompts), write=out.append)
    text = "\n".join(out)
    assert "you are B (seat 1), idle is A" in text and "G: a general" in text and "?: fog" in text
    assert prompts[0] == "tick 0, your move (B)> "
    assert "you (B): army" in text and "agent (A): army" in text
    env = evaluate.maps(1, 4, 0, 400)
    env.reset()
    rows = env.render(0).split("\n")[1:]
    assert all(len(row) == 6 * env.width for row in rows)
    general = [row[c * 6:(c + 1) * 6] for row in rows for c in range(env.width) if "G" in row[c * 6:(c + 1) * 6]]
    assert len(general) == 2 and all(cell.endswith("G ") for cell in general)  # "G" never runs into the next cell


def test_the_page_draws_players_in_the_engine_s_colours():
    """generals.html keeps its own copy of render.py's colours (a static page): the same list."""
    import re
    page = bot.PAGE.read_text()
    listed = re.search(r"const COLOURS = \[(.*?)\];", page, re.S).group(1)
    assert re.findall(r'"(#[0-9a-f]{6})"', listed) == render.PLAYER_COLOURS


def test_the_server_shows_the_page_and_plays_posted_replays(tmp_path):
    import json as json_module
    import urllib.error
    import urllib.request
    replay = Path(__file__).resolve().parent / "data" / "replays" / "5XKpkibKU.gioreplay"
    with bot.LocalServer() as server:
        page = urllib.request.urlopen(server.url + "/").read().decode()
        assert "<title>generals.io: watch and play</title>" in page
        request = urllib.request.Request(server.url + "/replay?name=5XKpkibKU.gioreplay", data=replay.read_bytes())
        timeline = json_module.loads(urllib.request.urlopen(request).read())
        result = replays.play_replay(replays.load_replay(replay))
        assert len(timeline["diffs"]) == timeline["result"]["final_tick"] == result["final_tick"]
        assert timeline["result"]["land"] == result["land"] and timeline["result"]["army"] == result["army"]
        assert timeline["usernames"] == replays.load_replay(replay).usernames
        bad = urllib.request.Request(server.url + "/replay?name=x.gior", data=b"not lz-string")
        with pytest.raises(urllib.error.HTTPError) as error:
            urllib.request.urlopen(bad)
        assert error.value.code == 400 and "x.gior" in json_module.loads(error.value.read())["error"]
        huge = urllib.request.Request(server.url + "/replay?name=big.gioreplay", data=b" " * (bot.MAX_REPLAY_BYTES + 1))
        with pytest.raises(urllib.error.HTTPError) as error:
            urllib.request.urlopen(huge)
        assert error.value.code == 413 and "far beyond any real replay" in json_module.loads(error.value.read())["error"]
        bomb = urllib.request.Request(server.url + "/replay?name=bomb.gior", data=lz_bomb(20_000))
        with pytest.raises(urllib.error.HTTPError) as error:   # 37 KB that would spell 200M characters
            urllib.request.urlopen(bomb)
        assert error.value.code == 400 and "far beyond any real replay" in json_module.loads(error.value.read())["error"]


def lz_bomb(n_codes: int) -> bytes:
    """An lz-string stream of 'a' and then ``n_codes`` back-references, each to the entry being
    made (w + w[0]): entry k is k + 1 characters, so the text is about n_codes^2 / 2 characters."""
    fields = [(0, 2), (ord("a"), 8)]          # an 8-bit literal
    size, enlarge_in, n_bits = 4, 4, 3        # the decoder's state after it (replays.lz_decompress)
    for _ in range(n_codes):
        fields.append((size, n_bits))
        size, enlarge_in = size + 1, enlarge_in - 1
        if enlarge_in == 0:
            enlarge_in, n_bits = 2 ** n_bits, n_bits + 1
    fields.append((2, n_bits))                # end of stream
    bits = [(value >> power) & 1 for value, n in fields for power in range(n)]
    bits += [0] * (-len(bits) % 16)
    units = [int("".join(map(str, bits[i:i + 16])), 2) for i in range(0, len(bits), 16)]
    return b"".join(u.to_bytes(2, "big") for u in units)


def test_a_replay_that_decompresses_beyond_any_real_one_is_refused(tmp_path):
    def units(data: bytes) -> list[int]:
        return [data[i] << 8 | data[i + 1] for i in range(0, len(data), 2)]
    assert replays.lz_decompress(units(lz_bomb(3))) == "a" + "aa" + "aaa" + "aaaa"   # a well-formed stream
    with pytest.raises(ValueError, match="more than 5 characters"):
        replays.lz_decompress(units(lz_bomb(3)), max_chars=5)
    with pytest.raises(ValueError, match="bomb.gior: not a readable .gior.*far beyond any real replay"):
        replays.load_replay(tmp_path / "bomb.gior", data=lz_bomb(20_000))



@pytest.mark.parametrize("flags,words", [(["--preset", "foo"], "--preset foo: unknown map preset"),
                                         (["--tick-seconds", "-1"], "--tick-seconds must be >= 0"),
                                         (["--max-ticks", "0"], "--max-ticks must be at least 1")])
def test_serve_refuses_a_bad_flag_at_start_up_by_its_name(flags, words, capsys):
    assert bot.main(["serve", "--port", "0", *flags]) == 1
    assert words in capsys.readouterr().err


def test_random_bad_events_get_gio_error_and_other_games_go_on():
    """A client sends 300 random events (unknown rooms, wrong types, missing arguments, moves off
    the board, events out of order) while two bots play a game: the server answers the bad ones
    with gio_error, and the bots' game ends as it would have."""
    import socketio
    rng = np.random.default_rng(0)
    names = ["join_private", "set_force_start", "join_1v1", "attack", "clear_moves", "surrender", "leave_game",
             "add_agent", "set_username", "no_such_event"]
    values = [None, 0, -5, 10 ** 9, 3.5, True, "", "x", "room", [], [1, 2], {}, {"a": 1}]
    with bot.LocalServer(tick_seconds=0.005, max_ticks=80) as server:
        errors = []

        async def fuzz():
            client = socketio.AsyncClient()
            client.on("gio_error", lambda message: errors.append(message))
            await client.connect(server.url)
            for _ in range(300):
                args = [values[i] for i in rng.integers(len(values), size=int(rng.integers(0, 5)))]
                await client.emit(str(rng.choice(names)), tuple(args))
            await client.emit("attack", (0, 1, False))   # in no game: an error whatever came before
            await asyncio.sleep(0.5)
            await client.disconnect()

        async def everything():
            cfgs = [bot.BotConfig("random", server=server.url, user_id=f"u{i}", game_id="fair", max_game_seconds=60)
                    for i in range(2)]
            clients = [bot.BotClient(cfg, log=lambda _: None) for cfg in cfgs]
            return await asyncio.gather(fuzz(), *(c.run() for c in clients), return_exceptions=True)
        outcome = asyncio.run(everything())
        assert not any(isinstance(r, BaseException) for r in outcome), outcome
        fair = [g for g in server.results if g["game_id"] == "fair"]
        assert len(fair) == 1 and fair[0]["turns"] <= 80
        assert len(errors) >= 20 and "attack: you are in no game" in errors[-1]
        import urllib.request
        assert b"<title>" in urllib.request.urlopen(server.url + "/").read()   # still serving


NODE_CLIENT = Path(__file__).parent / "data" / "js"


def node_with_socketio_client() -> str | None:
    """node, where it can load socket.io's JavaScript client (.ci/run installs it with npm)."""
    node = shutil.which("node")
    if node is None:
        return None
    found = subprocess.run([node, "-e", "require('socket.io-client')"], cwd=NODE_CLIENT, capture_output=True)
    return node if found.returncode == 0 else None


@pytest.mark.skipif(node_with_socketio_client() is None, reason="needs node and the npm package socket.io-client "
                                                               "(npm install --prefix tests/data/js socket.io-client@4.8.4)")
def test_a_client_the_project_did_not_write_plays_a_game_on_the_local_server():
    """socket.io's own JavaScript client, running a minimal bot written from the bot API's
    documented events (tests/data/js/random_bot.js), plays a whole game against FloBot."""
    with bot.LocalServer(tick_seconds=0.01, max_ticks=300) as server:
        js = subprocess.Popen([node_with_socketio_client(), "random_bot.js", server.url, "room", "js-user"],
                              cwd=NODE_CLIENT, stdout=subprocess.PIPE, text=True)
        time.sleep(0.5)   # the JS client joins first
        results = play_clients([bot.BotConfig("flobot", server=server.url, user_id="flo", game_id="room",
                                              max_game_seconds=60)])[1]
        out = json.loads(js.communicate(timeout=60)[0].strip().splitlines()[-1])
        (game,) = server.results
    assert out["result"] in ("won", "lost") and out["updates"] > 10 and out["playerIndex"] in (0, 1)
    assert results[0][0]["result"] == ("won" if out["result"] == "lost" else "lost")
    assert game["winner"] == (out["playerIndex"] if out["result"] == "won" else 1 - out["playerIndex"])


def test_the_player_who_falls_gets_the_board_of_the_tick_it_fell_on_before_game_lost():
    """The page drew the last board one tick stale (the general still standing after "You lost"):
    the fallen player's final game_update now comes before its game_lost."""
    with bot.LocalServer(tick_seconds=0.01, max_ticks=1000) as server:
        cfgs = [bot.BotConfig(agent, server=server.url, user_id=f"user{i}", game_id="room", max_game_seconds=60)
                for i, agent in enumerate(("flobot", "idle"))]
        clients, results = play_clients(cfgs)
        (game,) = server.results
    by_seat = {client.player: r[0] for client, r in zip(clients, results)}
    assert game["winner"] >= 0 and by_seat[game["winner"]]["result"] == "won"   # FloBot takes an idle general
    assert by_seat[1 - game["winner"]]["turns"] == game["turns"] == by_seat[game["winner"]]["turns"]
