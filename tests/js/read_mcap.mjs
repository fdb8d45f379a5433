// Reads an MCAP file the way Foxglove does (@mcap/core McapIndexedReader + zstd), decodes
// every message with its channel's schema and prints a JSON summary.
// Usage: node read_mcap.mjs FILE   (exit 1 if anything fails to decode)
import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { decompress as zstdDecompress } from "fzstd";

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
  const info = { topic: ch.topic, ok: true, schemaName: schema?.name ?? null, properties: [] };
  if (!schema) { errors.push(`${ch.topic}: no schema`); info.ok = false; }
  else {
    if (schema.encoding !== "jsonschema") errors.push(`${ch.topic}: schema encoding ${schema.encoding}`);
    try {
      const js = JSON.parse(decoder.decode(schema.data));
      info.properties = Object.keys(js.properties ?? {});
    } catch (e) { errors.push(`${ch.topic}: schema not JSON: ${e}`); }
  }
  if (ch.messageEncoding !== "json") errors.push(`${ch.topic}: message encoding ${ch.messageEncoding}`);
  channelInfo.set(id, info);
  topics[ch.topic] = { count: 0, fields: [], schema: info.schemaName, firstLogTime: null, lastLogTime: null };
}
const fieldSets = new Map();
for await (const msg of reader.readMessages()) {
  const info = channelInfo.get(msg.channelId);
  const t = topics[info.topic];
  let obj;
  try { obj = JSON.parse(decoder.decode(msg.data)); }
  catch (e) { errors.push(`${info.topic}: message not JSON: ${e}`); continue; }
  const fs = fieldSets.get(info.topic) ?? new Set();
  for (const k of Object.keys(obj)) {
    fs.add(k);
    if (info.properties.length && !info.properties.includes(k)) errors.push(`${info.topic}: field ${k} not in schema`);
  }
  fieldSets.set(info.topic, fs);
  t.count += 1;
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
