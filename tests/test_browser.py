"""The page of `bot.py serve` in a real headless browser (Debian's chromium and chromium-driver,
driven by selenium): a replay watched tick by tick against the engine, and a whole game played
by key presses against an agent, its shown result against the server's.

Set GENERALS_SCREENSHOTS=DIR to save a screenshot of each into DIR (the README's pictures)."""
import os
import time
import shutil
from collections import deque
from pathlib import Path

import numpy as np
import pytest

import bot
import evaluate
import generals_env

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


def shown_scores(driver):
    """[(name, land, army)] of the page's score table, player by player."""
    rows = driver.find_elements(By.CSS_SELECTOR, "#scores tr.player")
    return [(row.find_element(By.CLASS_NAME, "name").text, int(row.find_element(By.CLASS_NAME, "land").text),
             int(row.find_element(By.CLASS_NAME, "army").text)) for row in rows]


def engine_scores(path):
    """{tick: [(land, army) per player]} of a replay played in the engine, and its result."""
    by_tick = {}

    def on_tick(tick, env):
        owner, army = env.owner[0], env.army[0]
        by_tick[tick] = [(int((owner == p).sum()), int(army[owner == p].sum())) for p in range(env.n_players)]
    result = generals_env.play_replay(generals_env.load_replay(path), on_tick=on_tick)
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
        replay = generals_env.load_replay(path)
        env = {}
        generals_env.play_replay(replay, on_tick=lambda tick, e: env.setdefault(tick, e.api_view(0, 1)) if tick == 50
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
        agent.clear()
        agent.send_keys("random")
        browser.find_element(By.ID, "start").click()
        WebDriverWait(browser, 30).until(lambda d: int(text(d, "tick")) > 5 if text(d, "tick") != "-" else False)
        browser.find_element(By.ID, "tab-watch").click()   # no replay open: an empty board, whatever ticks pass
        time.sleep(0.5)
        assert not browser.find_elements(By.CSS_SELECTOR, "#board .tile") and text(browser, "tick") == "-"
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
                if SHOTS and next_march == 30:
                    browser.save_screenshot(str(Path(SHOTS) / "play.png"))
                next_march = tick + len(path) + 30
            WebDriverWait(browser, 20).until(lambda d: text(d, "result") or int(text(d, "tick")) > tick)
        assert server.results, "the server recorded no finished game"
        winner = server.results[-1]["winner"]
        shown = text(browser, "result")
        assert shown == ("You won!" if winner == 0 else "A draw: nobody won by the tick cap." if winner < 0
                         else "You lost: random (agent) captured your general.")
