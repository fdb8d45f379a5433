// Reads an MCAP file the way Foxglove does (@mcap/core McapIndexedReader + zstd), decodes
// every message with its channel's schema the way Foxglove does for ROS 2 (ros2msg schemas
// parsed by @foxglove/rosmsg, CDR messages by @foxglove/rosmsg2-serialization) and prints a
// JSON summary: per topic the count, the fields, and per numeric field the sum of its finite
// values and the count of the others (so a caller can compare the values with its own decoder).
// Usage: node read_mcap.mjs FILE   (exit 1 if anything fails to decode)
import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { decompress as zstdDecompress } from "fzstd";
import { parse as parseMessageDefinition } from "@foxglove/rosmsg";
import { MessageReader } from "@foxglove/rosmsg2-serialization";

const path = process.argv[2];
if (!path) {
  console.error("usage: node read_mcap.mjs FILE");
  process.exit(2);
}

const fh = await open(path, "r");
const readable = {
  size: async () => BigInt((await fh.stat()).size),
  read: async (offset, length) => {
    const buf = new Uint8Array(Number(length));
    const { bytesRead } = await fh.read(buf, 0, Number(length), Number(offset));
    if (bytesRead !== Number(length)) throw new Error("short read");
    return buf;
  },
};
const decompressHandlers = {
  zstd: (data, decompressedSize) => {
    const out = zstdDecompress(data, new Uint8Array(Number(decompressedSize)));
    if (out.byteLength !== Number(decompressedSize)) throw new Error("zstd size mismatch");
    return out;
  },
};

const errors = [];
const topics = {};
const reader = await McapIndexedReader.Initialize({ readable, decompressHandlers });
const decoder = new TextDecoder();
const channelInfo = new Map();
for (const [id, ch] of reader.channelsById) {
  const schema = reader.schemasById.get(ch.schemaId);
  const info = { topic: ch.topic, ok: true, schemaName: schema?.name ?? null, properties: [], reader: null };
  if (!schema) { errors.push(`${ch.topic}: no schema`); info.ok = false; }
  else {
    if (schema.encoding !== "ros2msg") errors.push(`${ch.topic}: schema encoding ${schema.encoding}`);
    try {
      const defs = parseMessageDefinition(decoder.decode(schema.data), { ros2: true });
      info.properties = defs[0].definitions.filter((d) => !d.isConstant).map((d) => d.name);
      info.reader = new MessageReader(defs);
    } catch (e) { errors.push(`${ch.topic}: schema not ros2msg: ${e}`); info.ok = false; }
  }
  if (ch.messageEncoding !== "cdr") errors.push(`${ch.topic}: message encoding ${ch.messageEncoding}`);
  channelInfo.set(id, info);
  topics[ch.topic] = { count: 0, fields: [], schema: info.schemaName, firstLogTime: null, lastLogTime: null,
                       sums: {}, nonFinite: {}, last: null };
}
const fieldSets = new Map();
const asNumber = (v) => (typeof v === "bigint" ? Number(v) : typeof v === "boolean" ? Number(v) : v);
for await (const msg of reader.readMessages()) {
  const info = channelInfo.get(msg.channelId);
  const t = topics[info.topic];
  if (!info.reader) continue;
  let obj;
  try { obj = info.reader.readMessage(msg.data); }
  catch (e) { errors.push(`${info.topic}: message not CDR of its schema: ${e}`); continue; }
  const fs = fieldSets.get(info.topic) ?? new Set();
  for (const [k, v] of Object.entries(obj)) {
    fs.add(k);
    if (info.properties.length && !info.properties.includes(k)) errors.push(`${info.topic}: field ${k} not in schema`);
    const x = asNumber(v);
    if (typeof x === "number") {
      if (Number.isFinite(x)) t.sums[k] = (t.sums[k] ?? 0) + x;
      else t.nonFinite[k] = (t.nonFinite[k] ?? 0) + 1;
    }
  }
  fieldSets.set(info.topic, fs);
  t.count += 1;
  t.last = JSON.parse(JSON.stringify(obj, (_k, v) => (typeof v === "bigint" ? Number(v) : v)));
  const lt = msg.logTime.toString();
  if (t.firstLogTime === null) t.firstLogTime = lt;
  t.lastLogTime = lt;
}
for (const [topic, fs] of fieldSets) topics[topic].fields = [...fs];
await fh.close();
const summary = {
  ok: errors.length === 0,
  errors: errors.slice(0, 20),
  messageCount: reader.statistics ? Number(reader.statistics.messageCount) : null,
  chunkCount: reader.chunkIndexes.length,
  metadata: reader.metadataIndexes.map((m) => m.name),
  attachments: reader.attachmentIndexes.map((a) => a.name),
  topics,
};
console.log(JSON.stringify(summary, null, 2));
process.exit(summary.ok ? 0 : 1);
