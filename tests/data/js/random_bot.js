// A minimal generals.io bot written from the bot API's documented events, with socket.io's own
// JavaScript client (npm package socket.io-client): it joins a custom game, force-starts, keeps
// the map and cities by their diffs, and each turn attacks from a random own tile with army > 1.
// Usage: node random_bot.js SERVER_URL GAME_ID USER_ID   (prints one JSON line when its game ends)
const { io } = require("socket.io-client");
const [server, gameId, userId] = process.argv.slice(2);
const socket = io(server, { transports: ["websocket"] });
let playerIndex = -1, map = [], cities = [], turns = 0, updates = 0;

function patch(old, diff) {            // [keep, n_changed, values..., keep, ...]
  const out = [];
  for (let i = 0; i < diff.length;) {
    out.push(...old.slice(out.length, out.length + diff[i++]));
    if (i < diff.length) { const n = diff[i++]; out.push(...diff.slice(i, i + n)); i += n; }
  }
  return out;
}

function finish(result) {
  console.log(JSON.stringify({ result, playerIndex, turns, updates }));
  socket.disconnect();
  process.exit(0);
}

socket.on("connect", () => {
  socket.emit("join_private", gameId, userId);
  socket.emit("set_force_start", gameId, true);
});
socket.on("game_start", (data) => { playerIndex = data.playerIndex; });
socket.on("game_update", (data) => {
  map = patch(map, data.map_diff); cities = patch(cities, data.cities_diff);
  turns = data.turn; updates += 1;
  const width = map[0], height = map[1], size = width * height;
  const armies = map.slice(2, 2 + size), terrain = map.slice(2 + size, 2 + 2 * size);
  const own = [...terrain.keys()].filter((i) => terrain[i] === playerIndex && armies[i] > 1);
  if (own.length === 0) return;
  const start = own[Math.floor(Math.random() * own.length)];
  const row = Math.floor(start / width), col = start % width;
  const ends = [[row - 1, col], [row + 1, col], [row, col - 1], [row, col + 1]]
    .filter(([r, c]) => r >= 0 && r < height && c >= 0 && c < width).map(([r, c]) => r * width + c);
  socket.emit("attack", start, ends[Math.floor(Math.random() * ends.length)], false);
});
socket.on("game_won", () => finish("won"));
socket.on("game_lost", () => finish("lost"));
setTimeout(() => finish("timeout"), 60000);
