#!/usr/bin/env node
// Reads an MCAP file with the TypeScript MCAP implementation (@mcap/core) and prints what it
// holds as one JSON document, for tests that check a recording with a reader other than the
// one that wrote it.
//
//   node tests/mcap_js/check_mcap.mjs FILE.mcap
//
// Two passes over the file, each validating every CRC it meets:
// - McapStreamReader (validateCrcs: true) over every byte: the structure from magic to
//   trailing magic, and each chunk's uncompressed CRC;
// - McapIndexedReader over the summary: the summary CRC (checked when the footer has one),
//   then every message through the chunk and message indexes, chunk CRCs again.
// The data-section CRC (in DataEnd; zero means the writer did not compute one) is computed
// here over the bytes before DataEnd, as neither reader checks it.
// Every message's data must be UTF-8 JSON that validates (ajv, JSON Schema 2020-12) against
// its channel's "jsonschema" schema.
//
// Each message is listed in file order with its data as text (null if not UTF-8) and sha256.
// Exit codes: 0 a valid file whose messages all validate; 1 an invalid file (the reason on
// stderr, no JSON); 2 usage; 3 a valid file with messages that fail their schema (listed in
// "validationFailures").

import { createHash } from "node:crypto";
import { open, readFile } from "node:fs/promises";

import { crc32 } from "@foxglove/crc";
import { McapIndexedReader, McapStreamReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";
import Ajv2020 from "ajv/dist/2020.js";

const JSON_SCHEMA_ENCODING = "jsonschema";

class InvalidFile extends Error {}

function fail(message) {
  throw new InvalidFile(`invalid MCAP: ${message}`);
}

/** Every record of the file, in file order, with each chunk's CRC validated. */
function streamRecords(bytes, decompressHandlers) {
  const reader = new McapStreamReader({ decompressHandlers, validateCrcs: true,
    includeChunks: true });
  reader.append(bytes);
  const records = [];
  for (let record; (record = reader.nextRecord()); ) {
    records.push(record);
  }
  if (!reader.done()) {
    fail(`the file ends before its footer and trailing magic (${reader.bytesRemaining()}`
      + " bytes of an incomplete record at the end)");
  }
  return records;
}

async function indexedRead(path, decompressHandlers) {
  const handle = await open(path, "r");
  try {
    const reader = await McapIndexedReader.Initialize({
      readable: new FileHandleReadable(handle), decompressHandlers,
    });
    const messages = [];
    for await (const message of reader.readMessages({ validateCrcs: true })) {
      messages.push(message);
    }
    const metadata = [];
    for await (const record of reader.readMetadata()) {
      metadata.push(record);
    }
    return { reader, messages, metadata };
  } finally {
    await handle.close();
  }
}

function sha256(data) {
  return createHash("sha256").update(data).digest("hex");
}

function utf8OrNull(data) {
  try {
    return new TextDecoder("utf-8", { fatal: true }).decode(data);
  } catch {
    return null;
  }
}

function messageKey(m) {
  return `${m.channelId}/${m.sequence}/${m.logTime}/${m.publishTime}/${sha256(m.data)}`;
}

function parseSchema(schema) {
  if (schema.encoding !== JSON_SCHEMA_ENCODING) {
    return undefined;
  }
  try {
    return JSON.parse(new TextDecoder("utf-8", { fatal: true }).decode(schema.data));
  } catch (error) {
    fail(`schema ${schema.id} (${schema.name}): not UTF-8 JSON: ${error.message}`);
  }
}

function compileValidators(schemas, parsed) {
  const ajv = new Ajv2020({ allErrors: true, strict: true });
  const validators = new Map();
  for (const schema of schemas) {
    const root = parsed.get(schema.id);
    if (root === undefined) {
      continue;
    }
    try {
      validators.set(schema.id, ajv.compile(root));
    } catch (error) {
      fail(`schema ${schema.id} (${schema.name}) is not a valid JSON Schema: ${error.message}`);
    }
  }
  return validators;
}

function validateMessage(message, channel, validators) {
  const where = { topic: channel.topic, sequence: String(message.sequence),
    logTime: String(message.logTime) };
  if (channel.messageEncoding !== "json") {
    return { ...where, errors: [`message encoding ${channel.messageEncoding}, not json`] };
  }
  let value;
  try {
    value = JSON.parse(new TextDecoder("utf-8", { fatal: true }).decode(message.data));
  } catch (error) {
    return { ...where, errors: [`not UTF-8 JSON: ${error.message}`] };
  }
  const validate = validators.get(channel.schemaId);
  if (validate === undefined) {
    return { ...where, errors: [`channel's schema ${channel.schemaId} is not a jsonschema`] };
  }
  if (validate(value)) {
    return undefined;
  }
  return { ...where, errors: validate.errors.map((e) => `${e.instancePath || "/"} ${e.message}`
    + (e.params && Object.keys(e.params).length ? ` ${JSON.stringify(e.params)}` : "")) };
}

async function check(path) {
  let bytes;
  try {
    bytes = new Uint8Array(await readFile(path));
  } catch (error) {
    throw new InvalidFile(`cannot read: ${error.message}`);
  }
  const decompressHandlers = await loadDecompressHandlers();

  let records;
  try {
    records = streamRecords(bytes, decompressHandlers);
  } catch (error) {
    if (error instanceof InvalidFile) throw error;
    fail(`stream reader: ${error.message}`);
  }
  const byType = (type) => records.filter((r) => r.type === type);
  const header = byType("Header")[0] ?? fail("no Header record");
  const chunks = byType("Chunk");
  const dataEnd = byType("DataEnd")[0] ?? fail("no DataEnd record");
  const streamed = byType("Message");

  let indexed;
  try {
    indexed = await indexedRead(path, decompressHandlers);
  } catch (error) {
    fail(`indexed reader: ${error.message}`);
  }
  const { reader } = indexed;

  // The index must lead to exactly the messages in the file.
  const streamedKeys = streamed.map(messageKey).sort();
  const indexedKeys = indexed.messages.map(messageKey).sort();
  if (streamedKeys.join("\n") !== indexedKeys.join("\n")) {
    fail(`the index leads to ${indexedKeys.length} messages, the file holds`
      + ` ${streamedKeys.length} (or they differ)`);
  }
  const statistics = reader.statistics;
  if (statistics && statistics.messageCount !== BigInt(streamed.length)) {
    fail(`Statistics say ${statistics.messageCount} messages, the file holds`
      + ` ${streamed.length}`);
  }

  const dataCrc = dataEnd.dataSectionCrc;
  const computedDataCrc = crc32(bytes.subarray(0, Number(reader.dataEndOffset)));
  if (dataCrc !== 0 && dataCrc !== computedDataCrc) {
    fail(`Incorrect data section CRC ${computedDataCrc} (expected ${dataCrc})`);
  }

  const schemas = [...reader.schemasById.values()].sort((a, b) => a.id - b.id);
  const channels = [...reader.channelsById.values()].sort((a, b) => a.id - b.id);
  const parsed = new Map(schemas.map((s) => [s.id, parseSchema(s)]));
  const validators = compileValidators(schemas, parsed);
  for (const message of streamed) {
    if (!reader.channelsById.has(message.channelId)) {
      fail(`a message on channel ${message.channelId}, which the summary does not list`);
    }
  }
  const failures = streamed
    .map((m) => validateMessage(m, reader.channelsById.get(m.channelId), validators))
    .filter((f) => f !== undefined);

  return {
    file: path,
    size: bytes.byteLength,
    header: { profile: header.profile, library: header.library },
    crc: {
      summary: { present: reader.footer.summaryCrc !== 0, valid: true },
      dataSection: { present: dataCrc !== 0, valid: dataCrc === 0 ? null : true,
        computed: computedDataCrc },
      chunks: { count: chunks.length, withCrc: chunks.filter((c) => c.uncompressedCrc !== 0)
        .length, valid: true },
    },
    chunkCompression: [...new Set(chunks.map((c) => c.compression))].sort(),
    statistics: statistics && {
      messageCount: String(statistics.messageCount), schemaCount: statistics.schemaCount,
      channelCount: statistics.channelCount, chunkCount: statistics.chunkCount,
      metadataCount: statistics.metadataCount,
    },
    schemas: schemas.map((s) => ({ id: s.id, name: s.name, encoding: s.encoding,
      data: parsed.get(s.id) ?? null })),
    channels: channels.map((c) => ({ id: c.id, topic: c.topic, schemaId: c.schemaId,
      messageEncoding: c.messageEncoding, metadata: Object.fromEntries(c.metadata) })),
    metadata: indexed.metadata.map((m) => ({ name: m.name,
      metadata: Object.fromEntries(m.metadata) })),
    messages: streamed.map((m) => ({
      topic: reader.channelsById.get(m.channelId).topic, channelId: m.channelId,
      sequence: String(m.sequence), logTime: String(m.logTime),
      publishTime: String(m.publishTime), size: m.data.byteLength, sha256: sha256(m.data),
      data: utf8OrNull(m.data),
    })),
    indexedMessages: indexed.messages.length,
    validationFailures: failures,
  };
}

async function main(argv) {
  if (argv.length !== 1) {
    process.stderr.write("usage: node check_mcap.mjs FILE.mcap\n");
    return 2;
  }
  let report;
  try {
    report = await check(argv[0]);
  } catch (error) {
    const reason = error instanceof InvalidFile ? error.message : error.stack ?? error;
    process.stderr.write(`check_mcap: ${argv[0]}: ${reason}\n`);
    return 1;
  }
  process.stdout.write(`${JSON.stringify(report, null, 1)}\n`);
  return report.validationFailures.length === 0 ? 0 : 3;
}

process.exitCode = await main(process.argv.slice(2));
