// Reads roadstream MCAP files with the TypeScript reader (@mcap/core, zstd chunks through
// @mcap/support, files through @mcap/nodejs) and validates EVERY message against the JSON
// Schema stored in the file's own schema record, with ajv's draft 2020-12 validator.
//
//   node validate_mcap.mjs FILE.mcap [FILE.mcap ...]
//
// Prints one JSON line: {"files": {FILE: {"messages": N, "topics": {topic: count},
// "schemas": {topic: schema name}, "invalid": N, "errors": [first few]}}}.
// Exit code 0 when every message of every file is valid JSON that its schema accepts,
// 1 when one is not, 2 on bad usage or an unreadable file.
import { open } from "node:fs/promises";

import { McapIndexedReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";
import Ajv2020 from "ajv/dist/2020.js";

const MAX_ERRORS = 10;

async function validateFile(path, decompressHandlers) {
  const handle = await open(path, "r");
  try {
    const reader = await McapIndexedReader.Initialize({
      readable: new FileHandleReadable(handle),
      decompressHandlers,
    });
    const ajv = new Ajv2020({ strict: false, allErrors: true });
    const validators = new Map(); // schema id -> compiled validator
    const decoder = new TextDecoder();
    const result = { messages: 0, topics: {}, schemas: {}, invalid: 0, errors: [] };
    const fail = (where, why) => {
      result.invalid += 1;
      if (result.errors.length < MAX_ERRORS) result.errors.push(`${where}: ${why}`);
    };
    for (const channel of reader.channelsById.values()) {
      const schema = reader.schemasById.get(channel.schemaId);
      result.schemas[channel.topic] = schema ? schema.name : null;
      result.topics[channel.topic] = 0;
      if (!schema || schema.encoding !== "jsonschema" || channel.messageEncoding !== "json") {
        fail(channel.topic, `channel is not json + jsonschema (message encoding ${channel.messageEncoding}, ` +
          `schema ${schema ? schema.encoding : "missing"})`);
        continue;
      }
      try {
        validators.set(channel.schemaId, ajv.compile(JSON.parse(decoder.decode(schema.data))));
      } catch (err) {
        fail(channel.topic, `schema ${schema.name} does not compile: ${err.message}`);
      }
    }
    for await (const message of reader.readMessages()) {
      const channel = reader.channelsById.get(message.channelId);
      result.messages += 1;
      result.topics[channel.topic] += 1;
      const where = `${channel.topic} #${message.sequence} (log_time ${message.logTime})`;
      const validate = validators.get(channel.schemaId);
      if (!validate) {
        fail(where, "no usable schema");
        continue;
      }
      let value;
      try {
        value = JSON.parse(decoder.decode(message.data));
      } catch (err) {
        fail(where, `not JSON: ${err.message}`);
        continue;
      }
      if (!validate(value)) fail(where, ajv.errorsText(validate.errors));
    }
    const stats = reader.statistics;
    if (stats && Number(stats.messageCount) !== result.messages) {
      fail(path, `statistics record says ${stats.messageCount} messages, read ${result.messages}`);
    }
    return result;
  } finally {
    await handle.close();
  }
}

async function main(paths) {
  if (paths.length === 0) {
    console.error("usage: node validate_mcap.mjs FILE.mcap [FILE.mcap ...]");
    return 2;
  }
  const decompressHandlers = await loadDecompressHandlers();
  const files = {};
  for (const path of paths) {
    try {
      files[path] = await validateFile(path, decompressHandlers);
    } catch (err) {
      console.error(`${path}: cannot read: ${err.message}`);
      return 2;
    }
  }
  console.log(JSON.stringify({ files }));
  return Object.values(files).some((f) => f.invalid > 0 || f.messages === 0) ? 1 : 0;
}

process.exitCode = await main(process.argv.slice(2));
