// An independent reader of a peghole recording: the TypeScript reference MCAP reader
// (@mcap/core), zstd by fzstd, protobuf messages decoded by protobufjs from the FileDescriptorSet
// that the file itself carries (what Foxglove does).  Prints a JSON summary for
// tests/test_foxglove.py.  Usage: node foxglove_reader.mjs RECORDING
import { readFile } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { decompress } from "fzstd";
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";

const bytes = new Uint8Array(await readFile(process.argv[2]));
const readable = {
  size: async () => BigInt(bytes.length),
  read: async (offset, size) => bytes.subarray(Number(offset), Number(offset + size)),
};
const reader = await McapIndexedReader.Initialize({
  readable,
  decompressHandlers: { zstd: (data, size) => decompress(data, new Uint8Array(Number(size))) },
});

const types = new Map(); // schema id -> protobuf Type
const schemas = {};
for (const ch of reader.channelsById.values()) {
  const schema = reader.schemasById.get(ch.schemaId);
  schemas[ch.topic] = schema.name;
  if (schema.encoding === "protobuf" && !types.has(schema.id)) {
    const set = descriptor.FileDescriptorSet.decode(schema.data);
    const root = protobuf.Root.fromDescriptor(set);
    types.set(schema.id, root.lookupType(schema.name));
  }
}
const topicOf = new Map([...reader.channelsById.values()].map((c) => [c.id, c]));

const counts = {};
const out = {
  schemas, counts, tf_pairs: 0, tf_flange: 0, cloud_points: 0, hole_entities: 0, signals_q_len: 0,
};
for await (const msg of reader.readMessages()) {
  const ch = topicOf.get(msg.channelId);
  counts[ch.topic] = (counts[ch.topic] ?? 0) + 1;
  const schema = reader.schemasById.get(ch.schemaId);
  if (ch.messageEncoding === "protobuf") {
    const m = types.get(schema.id).decode(msg.data);
    if (ch.topic === "/tf") {
      out.tf_pairs = Math.max(out.tf_pairs, m.transforms.length);
      for (const t of m.transforms) {
        if (t.parentFrameId === "base" && t.childFrameId === "flange") out.tf_flange += 1;
      }
    }
    if (ch.topic === "/reconstruct/merged/cloud") out.cloud_points = m.data.length / m.pointStride;
    if (ch.topic === "/localize/holes") out.hole_entities = m.entities.length;
  } else if (ch.topic === "/robot/signals" && counts[ch.topic] === 1) {
    out.signals_q_len = JSON.parse(new TextDecoder().decode(msg.data)).q.length;
  }
}
console.log(JSON.stringify(out));
