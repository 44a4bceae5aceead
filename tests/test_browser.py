"""The page of `bot.py serve` in a real headless browser (Debian's chromium and chromium-driver,
driven by selenium): a replay watched tick by tick against the engine, and a whole game played
by key presses against an agent, its shown result against the server's; then the look of
generals.io: icons, a board fitted to the window and zoomed, move arrows, where the selection may
go, the ranked leaderboard, the turn counter, and a prompt "disconnected" when the server goes.

Set GENERALS_SCREENSHOTS=DIR to save a screenshot of each into DIR (the README's pictures)."""
import contextlib
import os
import threading
import time
import shutil
from collections import deque
from pathlib import Path

import numpy as np
import pytest

import bot
import evaluate
import generals_env
import replays

CHROMIUM, DRIVER = shutil.which("chromium"), shutil.which("chromedriver")
try:
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.common.by import By
    from selenium.webdriver.common.keys import Keys
    from selenium.webdriver.support.ui import WebDriverWait
except ImportError:
    webdriver = None

pytestmark = [pytest.mark.slow, pytest.mark.skipif(
    webdriver is None or not (CHROMIUM and DRIVER),
    reason="no headless browser: apt-get install chromium chromium-driver && pip install selenium")]
SHOTS = os.environ.get("GENERALS_SCREENSHOTS")
V16_REPLAY = Path(__file__).resolve().parent / "data" / "replays" / "v15plus" / "s8BsB7Tfg.gior"


@pytest.fixture(scope="module")
def browser():
    options = Options()
    for argument in ("--headless=new", "--no-sandbox", "--disable-dev-shm-usage", "--window-size=1100,1120"):
        options.add_argument(argument)
    options.binary_location = CHROMIUM
    driver = webdriver.Chrome(service=Service(DRIVER), options=options)
    yield driver
    driver.quit()


def text(driver, element_id):
    return driver.find_element(By.ID, element_id).text


def shown_scores(driver, ranked=False):
    """[(name, land, army)] of the page's score table, player by player (ranked: in the order shown)."""
    rows = driver.find_elements(By.CSS_SELECTOR, "#scores tr.player")
    if not ranked:
        rows.sort(key=lambda row: int(row.get_attribute("data-player")))
    return [(row.find_element(By.CLASS_NAME, "name").text, int(row.find_element(By.CLASS_NAME, "land").text),
             int(row.find_element(By.CLASS_NAME, "army").text)) for row in rows]


def engine_scores(path):
    """{tick: [(land, army) per player]} of a replay played in the engine, and its result."""
    by_tick = {}

    def on_tick(tick, env):
        owner, army = env.owner[0], env.army[0]
        by_tick[tick] = [(int((owner == p).sum()), int(army[owner == p].sum())) for p in range(env.n_players)]
    result = replays.play_replay(replays.load_replay(path), on_tick=on_tick)
    return by_tick, result


def seek(driver, tick):
    driver.execute_script("const s = document.getElementById('seek'); s.value = arguments[0];"
                          "s.dispatchEvent(new Event('input'));", tick)


def open_replay(driver, server, path):
    driver.get(server.url)
    driver.find_element(By.ID, "replay-file").send_keys(str(Path(path).resolve()))
    WebDriverWait(driver, 30).until(lambda d: text(d, "tick") == "0" and d.find_elements(By.CSS_SELECTOR,
                                                                                         "#scores tr.player"))


def test_a_saved_game_watched_tick_by_tick_shows_the_engine_s_board(browser, tmp_path):
    """A game saved by match --replays: the tick, each player's land and army at several ticks, the
    fog of a player, stepping, playing and pausing, and who won."""
    evaluate.match("flobot", "random", 2, seed=11, replays=tmp_path)
    path = tmp_path / "11_0000.gioreplay"
    by_tick, result = engine_scores(path)
    with bot.LocalServer() as server:
        open_replay(browser, server, path)
        final = result["final_tick"]
        for tick in (0, 1, 2, 25, 50, final // 2, final - 1, final):
            seek(browser, tick)
            assert text(browser, "tick") == str(tick)
            assert [(land, army) for _, land, army in shown_scores(browser)] == by_tick[tick], tick
        assert [name for name, _, _ in shown_scores(browser)] == ["flobot", "random"]
        assert text(browser, "result") == f"flobot won at tick {final}" and result["winner"] == 0
        # the fog of player 1: what it cannot see is dark, as the engine's view of it says
        seek(browser, 50)
        browser.find_element(By.CSS_SELECTOR, "#fog option[value='1']").click()
        replay = replays.load_replay(path)
        env = {}
        replays.play_replay(replay, on_tick=lambda tick, e: env.setdefault(tick, e.api_view(0, 1)) if tick == 50
                            else None)
        fogged = sum(t in (-3, -4) for t in env[50]["terrain"])
        assert len(browser.find_elements(By.CSS_SELECTOR, "#board .tile.fog")) == fogged > 0
        browser.find_element(By.ID, "step-forward").click()
        assert text(browser, "tick") == "51"
        browser.find_element(By.ID, "step-back").click()
        browser.find_element(By.ID, "step-back").click()
        assert text(browser, "tick") == "49"
        browser.find_element(By.ID, "play-pause").click()
        WebDriverWait(browser, 10).until(lambda d: int(text(d, "tick")) >= 52)
        browser.find_element(By.ID, "play-pause").click()
        paused = text(browser, "tick")
        assert browser.find_element(By.ID, "play-pause").text == "Play"
        assert text(browser, "tick") == paused


def test_the_official_version_16_replay_with_its_trade_in_the_page(browser):
    by_tick, result = engine_scores(V16_REPLAY)
    with bot.LocalServer() as server:
        open_replay(browser, server, V16_REPLAY)
        for tick in (50, 137, 138, 200, result["final_tick"]):
            seek(browser, tick)
            assert [(land, army) for _, land, army in shown_scores(browser)] == by_tick[tick], tick
        seek(browser, 140)
        assert text(browser, "result") == "EklipZ and vasi3 traded generals"
        if SHOTS:
            browser.save_screenshot(str(Path(SHOTS) / "watch.png"))
        seek(browser, result["final_tick"])
        assert text(browser, "result") == f"EklipZ won at tick {result['final_tick']}"


def test_a_bad_file_gets_the_reason_in_the_page_and_clears_the_board(browser, tmp_path):
    evaluate.match("flobot", "random", 1, seed=11, replays=tmp_path)
    bad = tmp_path / "bad.gioreplay"
    bad.write_text("{not json")
    with bot.LocalServer() as server:
        open_replay(browser, server, tmp_path / "11_0000.gioreplay")
        browser.find_element(By.ID, "replay-file").send_keys(str(bad))
        WebDriverWait(browser, 10).until(lambda d: "not JSON" in text(d, "status"))
        assert not browser.find_elements(By.CSS_SELECTOR, "#board .tile") and not shown_scores(browser)
        assert text(browser, "tick") == "-"


def test_of_replays_picked_in_quick_succession_the_last_one_is_shown(browser, tmp_path):
    """The first pick's answer is held back until the second's has arrived: the page still shows
    the second."""
    evaluate.match("flobot", "random", 2, seed=11, replays=tmp_path)
    first, second = tmp_path / "11_0000.gioreplay", tmp_path / "11_0001.gioreplay"
    with bot.LocalServer() as server:
        browser.get(server.url)
        browser.execute_script("""
            const realFetch = window.fetch, held = [];
            window.fetch = async (url, options) => {
              const answer = realFetch(url, options);
              if (url.includes("11_0000")) { await new Promise((go) => held.push(go)); }
              else { answer.then(() => setTimeout(() => held.forEach((go) => go()), 300)); }
              return answer;
            };""")
        picker = browser.find_element(By.ID, "replay-file")
        picker.send_keys(str(first))
        picker.send_keys(str(second))
        WebDriverWait(browser, 20).until(lambda d: "11_0001" in text(d, "status"))
        time.sleep(1.0)   # the held answer to the first pick has come back by now
        assert "11_0001" in text(browser, "status") and text(browser, "tick") == "0"


def test_the_watch_tab_never_shows_the_live_game(browser):
    with bot.LocalServer(tick_seconds=0.05, max_ticks=400) as server:
        browser.get(server.url)
        browser.find_element(By.ID, "tab-play").click()
        agent = browser.find_element(By.ID, "agent")
        agent.clear()
        agent.send_keys("no_such_agent")   # a bad spec: its error, and no board under it
        browser.find_element(By.ID, "start").click()
        WebDriverWait(browser, 20).until(lambda d: "no_such_agent" in text(d, "status"))
        assert not browser.find_elements(By.CSS_SELECTOR, "#board .tile")
        time.sleep(0.5)   # the refused game leaves no room behind with the person waiting in it
        assert not server.rooms
        agent.clear()
        agent.send_keys("random")
        browser.find_element(By.ID, "start").click()
        WebDriverWait(browser, 30).until(lambda d: int(text(d, "tick")) > 5 if text(d, "tick") != "-" else False)
        assert text(browser, "status") == "playing as the red player against random (agent)"
        browser.find_element(By.ID, "tab-watch").click()   # no replay open: an empty board, whatever ticks pass
        time.sleep(0.5)
        assert not browser.find_elements(By.CSS_SELECTOR, "#board .tile") and text(browser, "tick") == "-"
        assert text(browser, "status") == ""   # the play tab's status line stays in the play tab
        browser.find_element(By.ID, "tab-play").click()    # and the game is still there, ticks on
        WebDriverWait(browser, 10).until(lambda d: browser.find_elements(By.CSS_SELECTOR, "#board .tile"))
        assert int(text(browser, "tick")) > 5


def path_to(env, start, goal):
    """Tiles from start to goal over land that is neither mountain nor city (breadth-first)."""
    kind, W = env.kind[0].ravel(), env.width
    previous, frontier = {start: None}, deque([start])
    while frontier:
        tile = frontier.popleft()
        if tile == goal:
            break
        r, c = divmod(tile, W)
        for rr, cc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
            nxt = rr * W + cc
            if 0 <= rr < env.height and 0 <= cc < W and nxt not in previous and (
                    nxt == goal or kind[nxt] not in (generals_env.MOUNTAIN, generals_env.CITY)):
                previous[nxt] = tile
                frontier.append(nxt)
    path = [goal]
    while previous[path[-1]] is not None:
        path.append(previous[path[-1]])
    return path[::-1]


KEYS = {(-1, 0): Keys.ARROW_UP, (1, 0): "s", (0, -1): Keys.ARROW_LEFT, (0, 1): "d"}   # arrows and WASD


def test_a_whole_game_played_by_key_presses_against_an_agent(browser):
    """The person (seat 0) gathers on the general, then clicks it and walks the stack to the
    enemy general with arrow keys and WASD, again and again, until the game ends; the page shows
    the result the server recorded."""
    with bot.LocalServer(tick_seconds=0.03, max_ticks=400, seed=3) as server:
        env = generals_env.GeneralsEnv(1, max_ticks=400, autoreset=False, seed=3 * 100003)  # the server's first map
        env.reset()
        mine, theirs = env.generals[0]
        path = path_to(env, int(mine), int(theirs))
        browser.get(server.url)
        browser.find_element(By.ID, "tab-play").click()
        agent = browser.find_element(By.ID, "agent")
        agent.clear()
        agent.send_keys("random")
        browser.find_element(By.ID, "start").click()
        WebDriverWait(browser, 30).until(lambda d: text(d, "status").startswith("playing"))
        body, next_march = browser.find_element(By.TAG_NAME, "body"), 30
        while not text(browser, "result"):
            tick = int(text(browser, "tick"))
            if tick >= next_march:
                browser.find_element(By.CSS_SELECTOR, f"#board [data-tile='{mine}']").click()
                for a, b in zip(path, path[1:]):
                    body.send_keys(KEYS[(b // env.width - a // env.width, b % env.width - a % env.width)])
                next_march = tick + len(path) + 30
            WebDriverWait(browser, 20).until(lambda d: text(d, "result") or int(text(d, "tick")) > tick)
        assert server.results, "the server recorded no finished game"
        winner = server.results[-1]["winner"]
        shown = text(browser, "result")
        assert shown == ("You won!" if winner == 0 else "A draw: nobody won by the tick cap." if winner < 0
                         else "You lost: random (agent) captured your general.")


# ------------------------------------------------------------------------------ the look and feel of generals.io

@contextlib.contextmanager
def window(driver, width, height):
    """The browser at another window size for a while (the fixture's is shared by the module)."""
    before = driver.get_window_size()
    driver.set_window_size(width, height)
    try:
        yield
    finally:
        driver.set_window_size(before["width"], before["height"])


def tile_px(driver):
    return driver.execute_script("return document.querySelector('#board .tile').getBoundingClientRect().width")


def first_map(seed):
    """The map of the first game of LocalServer(seed=seed)."""
    env = generals_env.GeneralsEnv(1, max_ticks=400, autoreset=False, seed=seed * 100003)
    env.reset()
    return env


def start_game(driver, server, agent="idle"):
    """The page plays seat 0 against ``agent``; returns once it shows the board of tick 0 (polled
    closely: the tests that need the tick-0 board run on slow ticks and act within one)."""
    driver.get(server.url)
    driver.find_element(By.ID, "tab-play").click()
    field = driver.find_element(By.ID, "agent")
    field.clear()
    field.send_keys(agent)
    driver.find_element(By.ID, "start").click()
    WebDriverWait(driver, 30, poll_frequency=0.05).until(
        lambda d: text(d, "tick") != "-" and d.find_elements(By.CSS_SELECTOR, "#board .tile"))


def selected(driver):
    tiles = driver.find_elements(By.CSS_SELECTOR, "#board .tile.selected")
    return [int(t.get_attribute("data-tile")) for t in tiles]


def step_key(width, a, b):
    return KEYS[(b // width - a // width, b % width - a % width)]


def test_generals_cities_mountains_and_fogged_obstacles_have_their_icons(browser):
    """Every general has a crown, every city a castle, every mountain its icon, and in a player's
    fog every mountain or city it cannot see the one obstacle icon; each icon is drawn (an inline
    SVG symbol, most of the tile), in generals.io's colours."""
    replay = replays.load_replay(V16_REPLAY)
    fogged = {}
    replays.play_replay(replay, on_tick=lambda tick, e: fogged.setdefault(tick, e.api_view(0, 0)["terrain"].count(-4))
                        if tick == 0 else None)
    with bot.LocalServer() as server:
        open_replay(browser, server, V16_REPLAY)
        count = lambda css: len(browser.find_elements(By.CSS_SELECTOR, css))
        assert count("#board .tile.general > svg.icon.crown") == count("#board svg.icon.crown") == len(replay.generals)
        assert count("#board .tile.city > svg.icon.city") == count("#board svg.icon.city") == len(replay.cities)
        assert count("#board .tile.mountain > svg.icon.mountain") == len(replay.mountains)
        assert count("#board svg.icon.obstacle") == 0   # nothing is fogged with the fog of nobody
        drawn = browser.execute_script("""
            return [...document.querySelectorAll('#board svg.icon')].map((icon) => {
              const href = icon.querySelector('use').getAttribute('href'), symbol = document.querySelector(href);
              return [symbol && symbol.tagName, icon.getBoundingClientRect().width / icon.parentElement.getBoundingClientRect().width];
            });""")
        assert drawn and all(tag == "symbol" and share >= 0.5 for tag, share in drawn)
        colour = lambda css: browser.find_element(By.CSS_SELECTOR, css).value_of_css_property("background-color")
        assert colour("#board .tile.city.neutral") == "rgba(128, 128, 128, 1)"   # neutral cities grey
        general = replay.generals[0]
        assert colour(f"#board [data-tile='{general}']") == "rgba(230, 49, 31, 1)"   # player 0's red
        browser.find_element(By.CSS_SELECTOR, "#fog option[value='0']").click()
        assert count("#board .tile.fog.obstacle > svg.icon.obstacle") == count("#board svg.icon.obstacle") \
            == fogged[0] > 0
        assert count("#board svg.icon.crown") == 1 and count("#board svg.icon.mountain") < len(replay.mountains)
        assert colour("#board .tile.fog.obstacle") == "rgba(57, 57, 57, 1)"   # fog dark


def test_a_24x24_replay_fits_a_1280x800_window_and_follows_its_size(browser):
    def fits():
        return browser.execute_script("""
            const board = document.getElementById('board').getBoundingClientRect(), stage = document.getElementById('stage');
            return board.left >= 0 && board.top >= 0 && board.right <= innerWidth && board.bottom <= innerHeight
              && stage.scrollWidth <= stage.clientWidth && stage.scrollHeight <= stage.clientHeight
              && document.documentElement.scrollHeight <= innerHeight && document.documentElement.scrollWidth <= innerWidth;""")
    replay = replays.load_replay(V16_REPLAY)
    assert (replay.width, replay.height) == (24, 24)
    with bot.LocalServer() as server, window(browser, 1280, 800):
        open_replay(browser, server, V16_REPLAY)
        seek(browser, 300)
        big = tile_px(browser)
        assert fits() and big >= 18, big   # fitted, not merely shrunk to nothing
        numbers = browser.execute_script("""
            return [...document.querySelectorAll('#board .tile.city, #board .tile.general')].filter((t) => t.querySelector('span').textContent)
              .map((t) => { const n = t.querySelector('span').getBoundingClientRect(), i = t.querySelector('svg.icon').getBoundingClientRect();
                            return [parseFloat(getComputedStyle(t).fontSize), (n.top + n.bottom) / 2 - (i.top + i.bottom) / 2, t.getBoundingClientRect().height]; });""")
        assert numbers and all(font >= 9 for font, _, _ in numbers)   # readable on a 24-wide map
        assert all(below > 0.15 * tile for _, below, tile in numbers)   # a number sits below its city's or general's icon
        if SHOTS:
            browser.save_screenshot(str(Path(SHOTS) / "page.png"))
        browser.set_window_size(1000, 640)
        WebDriverWait(browser, 5).until(lambda d: tile_px(d) < big)
        assert fits()


def test_zoom_by_buttons_keys_and_the_mouse_wheel(browser):
    with bot.LocalServer() as server, window(browser, 1280, 800):
        open_replay(browser, server, V16_REPLAY)
        fitted = tile_px(browser)
        browser.find_element(By.ID, "zoom-in").click()
        zoomed = tile_px(browser)
        assert zoomed > fitted
        body = browser.find_element(By.TAG_NAME, "body")
        body.send_keys("+")
        assert tile_px(browser) > zoomed
        assert browser.execute_script("const s = document.getElementById('stage'); return s.scrollHeight > s.clientHeight")
        body.send_keys("-")
        body.send_keys("-")
        assert tile_px(browser) == fitted
        browser.find_element(By.ID, "zoom-out").click()
        assert tile_px(browser) < fitted
        browser.execute_script("document.getElementById('stage').dispatchEvent(new WheelEvent('wheel', "
                               "{deltaY: -100, clientX: 400, clientY: 400, bubbles: true, cancelable: true}))")
        browser.execute_script("document.getElementById('stage').dispatchEvent(new WheelEvent('wheel', "
                               "{deltaY: -100, clientX: 400, clientY: 400, bubbles: true, cancelable: true}))")
        assert tile_px(browser) > fitted
        browser.find_element(By.ID, "zoom-fit").click()
        assert tile_px(browser) == fitted and text(browser, "zoom-level") == "100%"


def test_the_leaderboard_ranks_players_by_army_then_land(browser):
    by_tick, result = engine_scores(V16_REPLAY)
    names = replays.load_replay(V16_REPLAY).usernames
    land_decides = [tick for tick, rows in by_tick.items()   # two players on one army, not on one land
                    if any(a1 == a2 and l1 != l2 for i, (l1, a1) in enumerate(rows) for l2, a2 in rows[i + 1:])]
    with bot.LocalServer() as server:
        open_replay(browser, server, V16_REPLAY)
        for tick in (land_decides[0], 140, 300, result["final_tick"]):
            seek(browser, tick)
            ranked = sorted(range(len(names)), key=lambda p: (-by_tick[tick][p][1], -by_tick[tick][p][0], p))
            assert shown_scores(browser, ranked=True) == [(names[p], *by_tick[tick][p]) for p in ranked], tick


def test_the_turn_counter_shows_turns_of_two_ticks_as_generals_io_and_bot_py_do(browser):
    with bot.LocalServer() as server:
        open_replay(browser, server, V16_REPLAY)
        for tick in (0, 1, 140, 141):
            seek(browser, tick)
            assert text(browser, "turn-counter") == f"Turn {tick // 2}"
            assert text(browser, "info") == f"tick {tick}"
            assert bot.tick_and_turn(tick) == f"tick {tick} (turn {tick // 2})"   # what bot.py prints, the same numbers
        assert browser.find_element(By.ID, "turn-counter").is_displayed()


def test_queued_moves_are_short_arrows_across_the_edge_clear_of_the_numbers(browser):
    """Six moves queued from the general towards FloBot's: six arrows, each across the edge between
    its start and end tiles, from 30% to 70% of the way between their centres (the numbers at the
    centres stay uncovered), inside the board (not clipped), 0.4 of a tile long."""
    env = first_map(3)
    mine, theirs = (int(g) for g in env.generals[0])
    path = path_to(env, mine, theirs)[:7]
    assert len(path) == 7
    with bot.LocalServer(tick_seconds=3.0, max_ticks=100, seed=3) as server:
        start_game(browser, server, "flobot")
        browser.find_element(By.CSS_SELECTOR, f"#board [data-tile='{mine}']").click()
        body = browser.find_element(By.TAG_NAME, "body")
        for a, b in zip(path, path[1:]):
            body.send_keys(step_key(env.width, a, b))
        arrows = browser.execute_script("""
            const box = document.getElementById('arrows').getBoundingClientRect(), board = document.getElementById('board');
            const centre = (i) => { const r = board.children[i].getBoundingClientRect(); return [r.left + r.width / 2, r.top + r.height / 2]; };
            const b = board.getBoundingClientRect();
            return [...document.querySelectorAll('#arrows .arrow')].map((line) => {
              const p = line.points, first = p[0], last = p[p.numberOfItems - 1], r = line.getBoundingClientRect();
              const start = Number(line.dataset.start), end = Number(line.dataset.end);
              return {start, end, from: [box.left + first.x, box.top + first.y], to: [box.left + last.x, box.top + last.y],
                      startCentre: centre(start), endCentre: centre(end), pitch: board.children[1].getBoundingClientRect().left - board.children[0].getBoundingClientRect().left,
                      inside: r.left >= b.left && r.right <= b.right && r.top >= b.top && r.bottom <= b.bottom,
                      shown: getComputedStyle(line).visibility === 'visible' && r.width + r.height > 0};
            });""")
        assert text(browser, "tick") == "0", "a tick passed: the server carried the moves out before the check"
        assert [(a["start"], a["end"]) for a in arrows] == list(zip(path, path[1:]))
        for a in arrows:
            step = np.subtract(a["endCentre"], a["startCentre"])
            assert np.allclose(a["from"], a["startCentre"] + 0.3 * step, atol=1), a
            assert np.allclose(a["to"], a["startCentre"] + 0.7 * step, atol=1), a
            assert abs(np.hypot(*np.subtract(a["to"], a["from"])) - 0.4 * a["pitch"]) < 1.5 and a["inside"] and a["shown"], a
        if SHOTS:
            browser.save_screenshot(str(Path(SHOTS) / "play.png"))
        body.send_keys("q")   # cleared: no arrows left
        assert not browser.find_elements(By.CSS_SELECTOR, "#arrows .arrow")


def walk_to_fogged_obstacle(env):
    """A walk from seat 0's general over plain land to a tile next to a mountain or city that the
    general and the walk's first steps (all a few ticks' moves can take) do not see; and that tile."""
    kind, W, H = env.kind[0].ravel(), env.width, env.height
    start = int(env.generals[0][0])
    sees = lambda a, b: max(abs(a // W - b // W), abs(a % W - b % W)) <= 1
    previous, frontier = {start: None}, deque([start])
    while frontier:
        tile = frontier.popleft()
        walk = [tile]
        while previous[walk[-1]] is not None:
            walk.append(previous[walk[-1]])
        walk = walk[::-1]
        r, c = divmod(tile, W)
        for rr, cc in ((r - 1, c), (r + 1, c), (r, c - 1), (r, c + 1)):
            nxt = rr * W + cc
            if not (0 <= rr < H and 0 <= cc < W):
                continue
            if kind[nxt] in (generals_env.MOUNTAIN, generals_env.CITY):
                if len(walk) >= 3 and not any(sees(nxt, t) for t in walk[:3]):
                    return walk, nxt
            elif nxt not in previous:
                previous[nxt] = tile
                frontier.append(nxt)
    raise AssertionError("no fogged obstacle within reach")


def test_the_selection_never_lands_on_a_fogged_obstacle(browser):
    """The selection follows the army into the fog, but a move into a fogged mountain or city
    leaves it where it was (it may be a mountain); off the map it stays too."""
    env = first_map(3)
    walk, obstacle = walk_to_fogged_obstacle(env)
    with bot.LocalServer(tick_seconds=2.0, max_ticks=100, seed=3) as server:
        start_game(browser, server)
        browser.find_element(By.CSS_SELECTOR, f"#board [data-tile='{walk[0]}']").click()
        body = browser.find_element(By.TAG_NAME, "body")
        for a, b in zip(walk, walk[1:]):
            body.send_keys(step_key(env.width, a, b))
            assert selected(browser) == [b]
        last = walk[-1]
        assert "obstacle" in browser.find_element(By.CSS_SELECTOR, f"#board [data-tile='{obstacle}']").get_attribute("class")
        body.send_keys(step_key(env.width, last, obstacle))
        assert selected(browser) == [last]
        browser.find_element(By.CSS_SELECTOR, f"#board [data-tile='{obstacle}']").click()   # not yours: no selection
        assert selected(browser) == [last]


def test_a_stopped_server_reads_disconnected_at_once(browser):
    """Stopping the server mid-game: "disconnected" within two seconds (the server's goodbye packet
    comes at once, its socket's close seconds later); then neither a new game nor a replay pretends
    to reach it."""
    server = bot.LocalServer(tick_seconds=0.1, max_ticks=2000).__enter__()
    try:
        start_game(browser, server)
        WebDriverWait(browser, 20).until(lambda d: int(text(d, "tick")) > 3 and text(d, "status").startswith("playing"))
    finally:
        stopping = threading.Thread(target=server.__exit__, args=(None, None, None))
        stopping.start()
    began = time.monotonic()
    WebDriverWait(browser, 2, poll_frequency=0.05).until(lambda d: "disconnected" in text(d, "status"))
    assert time.monotonic() - began < 2 and "playing" not in text(browser, "status")
    stopping.join()
    browser.find_element(By.ID, "start").click()   # nobody there to connect to
    WebDriverWait(browser, 2, poll_frequency=0.05).until(lambda d: "disconnected" in text(d, "status"))
    browser.find_element(By.ID, "tab-watch").click()
    browser.find_element(By.ID, "replay-file").send_keys(str(V16_REPLAY))
    WebDriverWait(browser, 5, poll_frequency=0.05).until(lambda d: "disconnected" in text(d, "status"))


def test_a_silent_server_is_asked_and_a_refused_answer_reads_disconnected(browser):
    """A game whose updates stop (ticks of 6 s): "waiting for the server" while the server still
    answers; "disconnected" as soon as it refuses (fetch made to fail as a refused connection does)."""
    with bot.LocalServer(tick_seconds=6.0, max_ticks=100) as server:
        start_game(browser, server)
        assert text(browser, "tick") == "0"
        WebDriverWait(browser, 3.5, poll_frequency=0.05).until(lambda d: "waiting for the server" in text(d, "status"))
        browser.execute_script("window.fetch = () => Promise.reject(new TypeError('Failed to fetch'));")
        WebDriverWait(browser, 1.5, poll_frequency=0.05).until(lambda d: "disconnected" in text(d, "status"))
        assert text(browser, "tick") == "0"
