// A Foxglove WebSocket client made of Foxglove's own library (@foxglove/ws-protocol's FoxgloveClient
// over a `ws` socket): connects to `ewbd run --live`, subscribes to topics, decodes each message
// with the schema the server advertised (ros2msg parsed by @foxglove/rosmsg, CDR read by
// @foxglove/rosmsg2-serialization, as Foxglove itself does) and prints a JSON summary.
//
//   node live_client.mjs URL SECONDS TOPIC...           count messages over SECONDS of stream time
//   node live_client.mjs --stall URL SECONDS TOPIC...   subscribe, then stop reading the socket
//
// The window: from the first message's timestamp + 0.5 s, SECONDS of message timestamps (the
// loop's own clock), so the count is the rate the client receives the loop's ticks at.
// foxglove-sdk 0.30's server accepts only the subprotocols foxglove.sdk.v1(.1); ws-protocol 0.8's
// client names foxglove.websocket.v1: the socket is opened with both.
import wsProtocol from "@foxglove/ws-protocol"; // CommonJS: its default export holds FoxgloveClient
import { parse as parseMessageDefinition } from "@foxglove/rosmsg";
import { MessageReader } from "@foxglove/rosmsg2-serialization";
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol;

const args = process.argv.slice(2);
const stall = args[0] === "--stall";
if (stall) args.shift();
const [url, secondsArg, ...topics] = args;
if (!url || !secondsArg || topics.length === 0) {
  console.error("usage: node live_client.mjs [--stall] URL SECONDS TOPIC...");
  process.exit(2);
}
const seconds = Number(secondsArg);
const ws = new WebSocket(url, ["foxglove.sdk.v1", FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const subs = new Map(); // subscription id -> {topic, reader, fields}
const stats = {};
const errors = [];
let windowStart = null; // message timestamps (ns, BigInt) of the counting window
let windowEnd = null;
let windowStartNs = null; // the same bounds as text, for the JSON summary
let windowEndNs = null;
let done = false;
const wallStart = Date.now();

function finish(extra = {}) {
  if (done) return;
  done = true;
  console.log(JSON.stringify({ ok: errors.length === 0, errors: errors.slice(0, 10), stalled: stall, topics: stats,
                               window_start_ns: windowStartNs, window_end_ns: windowEndNs,
                               wall_s: (Date.now() - wallStart) / 1000, ...extra }));
  try { ws.terminate(); } catch (_) { /* gone */ }
  process.exit(errors.length === 0 ? 0 : 1);
}

client.on("error", (e) => { errors.push(`client: ${e?.message ?? e}`); });
client.on("close", () => finish({ closed_by_server: true }));
client.on("advertise", (channels) => {
  for (const ch of channels) {
    if (!topics.includes(ch.topic)) continue;
    if (ch.encoding !== "cdr" || ch.schemaEncoding !== "ros2msg") {
      errors.push(`${ch.topic}: ${ch.encoding}/${ch.schemaEncoding}, not cdr/ros2msg`);
      continue;
    }
    const defs = parseMessageDefinition(ch.schema, { ros2: true });
    const id = client.subscribe(ch.id);
    subs.set(id, { topic: ch.topic, reader: new MessageReader(defs),
                   fields: defs[0].definitions.filter((d) => !d.isConstant).map((d) => d.name) });
    stats[ch.topic] = { count: 0, received: 0, fields: [], last: null, schemaName: ch.schemaName };
  }
  if (stall && subs.size === topics.length) {
    // subscribed: now never read again (the kernel buffers fill, the server must cope)
    setTimeout(() => ws._socket.pause(), 50);
    setTimeout(() => finish({ received_before_stall: Object.values(stats).reduce((a, s) => a + s.received, 0) }),
               seconds * 1000);
  }
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const sub = subs.get(subscriptionId);
  if (!sub) return;
  const st = stats[sub.topic];
  st.received += 1;
  let msg;
  try {
    msg = sub.reader.readMessage(new Uint8Array(data.buffer, data.byteOffset, data.byteLength));
  } catch (e) {
    errors.push(`${sub.topic}: not CDR of its schema: ${e}`);
    return;
  }
  if (stall) return;
  const ts = BigInt(timestamp);
  if (windowStart === null) {
    windowStart = ts + 500_000_000n;
    windowEnd = windowStart + BigInt(Math.round(seconds * 1e9));
    windowStartNs = windowStart.toString();
    windowEndNs = windowEnd.toString();
  }
  if (ts >= windowStart && ts < windowEnd) st.count += 1;
  st.fields = Object.keys(msg);
  st.last = JSON.parse(JSON.stringify(msg, (_k, v) => (typeof v === "bigint" ? Number(v) : v)));
  if (ts >= windowEnd + 200_000_000n) finish({ window_s: seconds });
});
setTimeout(() => finish({ timeout: true }), (seconds + 30) * 1000);
