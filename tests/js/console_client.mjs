// A Foxglove client made of Foxglove's own library (@foxglove/ws-protocol's FoxgloveClient over a
// `ws` socket), driven line by line for the console tests (tests/test_live_control*.py): one JSON
// command per line on stdin, one JSON answer per line on stdout.
//
//   node console_client.mjs URL
//
// First line out, once the server has said what it offers: {"ready": true, "serverInfo": ..., "services": [...]}
// Commands:
//   {"op": "call", "service": "ewb/arm", "request": {...} | "raw": "text", "timeout_s": 10}
//        -> {"ok": true, "response": {...}, "ms": t} | {"ok": false, "error": "message", "ms": t}
//   {"op": "get", "names": [...]}           -> {"parameters": [...]}   (the answer with this request's id)
//   {"op": "set", "parameters": [{"name": n, "value": v}]}  -> {"parameters": [...], "ms": t}
//   {"op": "subscribe", "names": [...]}     -> {"ok": true}
//   {"op": "events"}                        -> {"pushed": [...], "status": [...]} since the last "events"
//   {"op": "flood", "service": S, "request": {...}, "seconds": T, "in_flight": N}
//        -> at the end: {"sent": n, "responses": n, "failures": n, "failure_messages": {...}, "calls_per_s": x}
//   {"op": "close"}                         -> exits
// foxglove-sdk 0.30's server accepts only the subprotocols foxglove.sdk.v1(.1); ws-protocol 0.8's
// client names foxglove.websocket.v1: the socket is opened with both.
import wsProtocol from "@foxglove/ws-protocol"; // CommonJS: its default export holds FoxgloveClient
import readline from "node:readline";
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol;
const url = process.argv[2];
if (!url) {
  console.error("usage: node console_client.mjs URL");
  process.exit(2);
}
const ws = new WebSocket(url, ["foxglove.sdk.v1", FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const enc = new TextEncoder();
const dec = new TextDecoder();
const out = (obj) => process.stdout.write(JSON.stringify(obj) + "\n");

let serverInfo = null;
let services = null; // name -> advertised service
const pendingCalls = new Map(); // callId -> {resolve, t0}
const pendingParams = new Map(); // request id -> {resolve, t0}
let pushed = [];
let statuses = [];
let nextCallId = 1;
let nextParamId = 1;
let markReady;
const ready = new Promise((resolve) => { markReady = resolve; });

function maybeReady() {
  if (serverInfo === null) return;
  const wantsServices = serverInfo.capabilities.includes("services");
  if (wantsServices && services === null) return;
  if (maybeReady.done) return;
  maybeReady.done = true;
  clearTimeout(notReady);
  out({ ready: true, serverInfo, services: Object.values(services ?? {}) });
  markReady();
}

client.on("serverInfo", (info) => { serverInfo = info; maybeReady(); });
client.on("advertiseServices", (list) => {
  services = services ?? {};
  for (const s of list) services[s.name] = s;
  maybeReady();
});
client.on("status", (m) => statuses.push({ level: m.level, message: m.message, id: m.id ?? null }));
client.on("parameterValues", (m) => {
  const waiting = m.id !== undefined ? pendingParams.get(m.id) : undefined;
  if (waiting) {
    pendingParams.delete(m.id);
    waiting.resolve({ parameters: m.parameters, ms: Date.now() - waiting.t0 });
  } else {
    pushed.push({ at_ms: Date.now(), parameters: m.parameters });
  }
});
function settle(callId, result) {
  const waiting = pendingCalls.get(callId);
  if (!waiting) return;
  pendingCalls.delete(callId);
  clearTimeout(waiting.timer);
  waiting.resolve({ ...result, ms: performance.now() - waiting.t0 });
}
client.on("serviceCallResponse", (m) => {
  const text = dec.decode(new Uint8Array(m.data.buffer, m.data.byteOffset, m.data.byteLength));
  let response;
  try { response = JSON.parse(text); } catch (_) { response = { not_json: text }; }
  settle(m.callId, { ok: true, response, encoding: m.encoding });
});
client.on("serviceCallFailure", (m) => settle(m.callId, { ok: false, error: m.message }));
client.on("error", (e) => out({ client_error: String(e?.message ?? e) }));
client.on("close", () => { out({ closed: true }); process.exit(0); });

function call(name, payload, timeoutS = 30) {
  const svc = services?.[name];
  if (!svc) return Promise.resolve({ ok: false, error: `no service ${name} advertised`, ms: 0 });
  const callId = nextCallId++;
  return new Promise((resolve) => {
    const timer = setTimeout(() => settle(callId, { ok: false, error: "timeout (no answer)" }), timeoutS * 1000);
    pendingCalls.set(callId, { resolve, t0: performance.now(), timer });
    client.sendServiceCallRequest({ serviceId: svc.id, callId, encoding: "json", data: enc.encode(payload) });
  });
}

function params(send) {
  const id = `p${nextParamId++}`;
  return new Promise((resolve) => {
    pendingParams.set(id, { resolve, t0: Date.now() });
    send(id);
  });
}

async function runFlood({ service, request, seconds, in_flight: inFlight }) {
  const payload = JSON.stringify(request ?? {});
  const end = performance.now() + seconds * 1000;
  const stats = { sent: 0, responses: 0, failures: 0, failure_messages: {} };
  const t0 = performance.now();
  async function worker() {
    while (performance.now() < end) {
      stats.sent += 1;
      const r = await call(service, payload, 30);
      if (r.ok) stats.responses += 1;
      else {
        stats.failures += 1;
        const key = r.error.slice(0, 80);
        stats.failure_messages[key] = (stats.failure_messages[key] ?? 0) + 1;
      }
    }
  }
  await Promise.all(Array.from({ length: inFlight ?? 8 }, worker));
  stats.seconds = (performance.now() - t0) / 1000;
  stats.calls_per_s = stats.sent / stats.seconds;
  return stats;
}

async function handle(cmd) {
  switch (cmd.op) {
    case "call":
      return call(cmd.service, cmd.raw ?? JSON.stringify(cmd.request ?? {}), cmd.timeout_s ?? 30);
    case "get":
      return params((id) => client.getParameters(cmd.names ?? [], id));
    case "set":
      return params((id) => client.setParameters(cmd.parameters, id));
    case "subscribe":
      client.subscribeParameterUpdates(cmd.names);
      return { ok: true };
    case "events": {
      const r = { pushed, status: statuses, now_ms: Date.now() };
      pushed = [];
      statuses = [];
      return r;
    }
    case "flood":
      return runFlood(cmd);
    case "close":
      ws.close();
      setTimeout(() => process.exit(0), 200);
      return { closing: true };
    default:
      return { error: `unknown op ${cmd.op}` };
  }
}

// commands are answered in order, one at a time (a flood runs to its end before the next), from ready on
const rl = readline.createInterface({ input: process.stdin });
let chain = ready;
rl.on("line", (line) => {
  if (!line.trim()) return;
  chain = chain.then(async () => out(await handle(JSON.parse(line))));
});
rl.on("close", () => chain.then(() => { try { ws.terminate(); } catch (_) { /* gone */ } process.exit(0); }));
const notReady = setTimeout(() => { out({ error: "no server info within 30 s" }); process.exit(1); }, 30000);
