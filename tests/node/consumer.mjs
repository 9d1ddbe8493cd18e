// A consumer of the handover schema written without any of our Python: it decodes every golden
// vector with a stock msgpack library, applies the envelope rules of docs/schema.md (identifier,
// major version, array bounds), validates envelope and payload against the committed JSON
// Schemas with ajv, decodes the raw little-endian arrays and compares every value with the
// documented one. Usage: node consumer.mjs <schema-dir>
import { createPublicKey, verify } from "node:crypto";
import { readFileSync, readdirSync } from "node:fs";
import { join } from "node:path";
import { decode } from "@msgpack/msgpack";
import Ajv2020 from "ajv/dist/2020.js";

const IDENTIFIER = "persephone.handover";
const SUPPORTED_MAJOR = 1;
const MAX_ARRAY_ELEMENTS = 64 * 1024 * 1024;
const DTYPES = {
  "|b1": [1, (v, o) => v.getUint8(o) !== 0],
  "|i1": [1, (v, o) => v.getInt8(o)],
  "|u1": [1, (v, o) => v.getUint8(o)],
  "<i2": [2, (v, o) => v.getInt16(o, true)],
  "<u2": [2, (v, o) => v.getUint16(o, true)],
  "<i4": [4, (v, o) => v.getInt32(o, true)],
  "<u4": [4, (v, o) => v.getUint32(o, true)],
  "<i8": [8, (v, o) => Number(v.getBigInt64(o, true))],
  "<u8": [8, (v, o) => Number(v.getBigUint64(o, true))],
  "<f4": [4, (v, o) => v.getFloat32(o, true)],
  "<f8": [8, (v, o) => v.getFloat64(o, true)],
};

class SchemaError extends Error {
  constructor(kind, message) {
    super(message);
    this.kind = kind;
  }
}

const isWireArray = (x) =>
  x !== null && typeof x === "object" && !(x instanceof Uint8Array) && !Array.isArray(x) &&
  Object.keys(x).sort().join(",") === "data,dtype,shape" && x.data instanceof Uint8Array;

function checkArrayBounds(node) {
  if (Array.isArray(node)) return node.forEach(checkArrayBounds);
  if (node === null || typeof node !== "object" || node instanceof Uint8Array) return;
  if (isWireArray(node)) {
    let n = 1;
    for (const d of node.shape) {
      n *= Number(d);
      if (n > MAX_ARRAY_ELEMENTS) throw new SchemaError("OversizedMessageError", `shape ${node.shape} over the bound`);
    }
    const [itemsize] = DTYPES[node.dtype] ?? [1];
    if (n > node.data.length) throw new SchemaError("OversizedMessageError", `shape ${node.shape} but ${node.data.length} bytes`);
    if (n * itemsize !== node.data.length) throw new SchemaError("MalformedMessageError", "array length mismatch");
    return;
  }
  Object.values(node).forEach(checkArrayBounds);
}

function wireArrayToLists(a) {
  const [itemsize, read] = DTYPES[a.dtype];
  const view = new DataView(a.data.buffer, a.data.byteOffset, a.data.byteLength);
  const flat = Array.from({ length: a.data.length / itemsize }, (_, i) => read(view, i * itemsize));
  const build = (dims, offset) => {
    if (dims.length === 0) return [flat[offset], offset + 1];
    const out = [];
    for (let i = 0; i < Number(dims[0]); i++) {
      const [item, next] = build(dims.slice(1), offset);
      out.push(item);
      offset = next;
    }
    return [out, offset];
  };
  return build(a.shape, 0)[0];
}

// The JSON rendering the schemas describe: bin -> base64 in the URL-safe alphabet with padding
// (RFC 4648 section 5, what pydantic writes); int64 -> Number (exactness is checked
// separately against the text of the documented file). `lists` also turns arrays into lists.
function render(node, lists) {
  if (typeof node === "bigint") return Number(node);
  if (node instanceof Uint8Array) return Buffer.from(node).toString("base64").replace(/\+/g, "-").replace(/\//g, "_");
  if (Array.isArray(node)) return node.map((x) => render(x, lists));
  if (node !== null && typeof node === "object") {
    if (lists && isWireArray(node)) return wireArrayToLists(node);
    return Object.fromEntries(Object.entries(node).map(([k, v]) => [k, render(v, lists)]));
  }
  return node;
}

function decodeEnvelope(bytes) {
  let tree;
  try {
    tree = decode(bytes, { useBigInt64: true });
  } catch (e) {
    throw new SchemaError("MalformedMessageError", `not msgpack: ${e.message}`);
  }
  if (tree === null || typeof tree !== "object" || Array.isArray(tree)) throw new SchemaError("MalformedMessageError", "top level is not a map");
  if (tree.identifier !== IDENTIFIER) throw new SchemaError("WrongIdentifierError", `identifier ${tree.identifier}`);
  const m = /^(\d+)\.(\d+)\.(\d+)$/.exec(tree.schema_version ?? "");
  if (!m) throw new SchemaError("MalformedMessageError", "bad schema_version");
  if (Number(m[1]) !== SUPPORTED_MAJOR) throw new SchemaError("UnsupportedVersionError", `major ${m[1]}`);
  checkArrayBounds(tree);
  // (1.4) Each kind's bound (x-max-message-bytes / -values of its JSON Schema, schema/limits.py):
  // a message over it is refused before its payload is validated.
  const schema = kindSchemas[tree.kind];
  if (schema) {
    const values = countValues(tree);
    if (bytes.length > schema["x-max-message-bytes"] || values > schema["x-max-message-values"]) {
      throw new SchemaError("OversizedMessageError", `${tree.kind}: ${bytes.length} bytes, ${values} values over its bound`);
    }
  }
  return tree;
}

// Values as schema/codec.py counts them: every map, list, string, number, bin, nil once, a map's keys included.
function countValues(node) {
  if (Array.isArray(node)) return 1 + node.reduce((n, x) => n + countValues(x), 0);
  if (node !== null && typeof node === "object" && !(node instanceof Uint8Array)) {
    return 1 + Object.values(node).reduce((n, x) => n + 1 + countValues(x), 0);
  }
  return 1;
}

function deepEqual(a, b, path) {
  if (Array.isArray(a) && Array.isArray(b)) {
    if (a.length !== b.length) throw new Error(`${path}: length ${a.length} != ${b.length}`);
    a.forEach((x, i) => deepEqual(x, b[i], `${path}[${i}]`));
  } else if (a !== null && b !== null && typeof a === "object" && typeof b === "object") {
    const keys = new Set([...Object.keys(a), ...Object.keys(b)]);
    for (const k of keys) deepEqual(a[k], b[k], `${path}.${k}`);
  } else if (a !== b) {
    throw new Error(`${path}: ${JSON.stringify(a)} != ${JSON.stringify(b)}`);
  }
}

const schemaDir = process.argv[2] ?? "../../schema";
const ajv = new Ajv2020({ strict: false, allErrors: true, validateFormats: false });
const validators = {};
const kindSchemas = {};
for (const f of readdirSync(join(schemaDir, "json"))) {
  const schema = JSON.parse(readFileSync(join(schemaDir, "json", f), "utf8"));
  kindSchemas[f.replace(/\.json$/, "")] = schema;
  validators[f.replace(/\.json$/, "")] = ajv.compile(schema);
}

let passed = 0;
let failed = 0;
const vectorDir = join(schemaDir, "vectors");
for (const file of readdirSync(vectorDir).filter((f) => f.endsWith(".msgpack")).sort()) {
  const name = file.replace(/\.msgpack$/, "");
  const docText = readFileSync(join(vectorDir, `${name}.json`), "utf8");
  const doc = JSON.parse(docText);
  try {
    const bytes = readFileSync(join(vectorDir, file));
    if (!doc.valid) {
      try {
        decodeEnvelope(bytes);
      } catch (e) {
        if (e.kind === doc.error) {
          passed++;
          console.log(`ok   ${name}: rejected with ${e.kind}`);
          continue;
        }
        throw new Error(`rejected with ${e.kind ?? e.message}, expected ${doc.error}`);
      }
      throw new Error(`accepted, expected ${doc.error}`);
    }
    const tree = decodeEnvelope(bytes);
    const kind = tree.kind;
    const wire = render(tree, false);
    if (!validators.envelope(wire)) throw new Error(`envelope: ${ajv.errorsText(validators.envelope.errors)}`);
    if (!validators[kind]) throw new Error(`no schema for kind ${kind}`);
    if (!validators[kind](wire.payload)) throw new Error(`${kind} wire payload: ${ajv.errorsText(validators[kind].errors)}`);
    const values = render(tree, true);
    if (!validators[kind](values.payload)) throw new Error(`${kind} list payload: ${ajv.errorsText(validators[kind].errors)}`);
    // Newer-minor vectors carry unknown fields that a decoder ignores: compare only documented keys.
    // (1.5) An older minor's vector lacks the fields added since (`absent_on_wire`): a decoder
    // gives them their documented default (null), and they must really be absent.
    const absent = doc.absent_on_wire ?? [];
    for (const k of absent) if (k in values.payload) throw new Error(`${k} is on the wire of an older-minor vector`);
    const payload = Object.fromEntries(
      Object.keys(doc.payload).map((k) => [k, absent.includes(k) ? null : values.payload[k]]),
    );
    deepEqual(payload, doc.payload, "payload");
    const envelope = Object.fromEntries(Object.keys(doc.envelope).map((k) => [k, values[k]]));
    deepEqual(envelope, doc.envelope, "envelope");
    // int64 stamps must survive exactly: compare digits with the documented file's text.
    const documented = /"stamp_ns": (-?\d+)/.exec(docText)[1];
    if (tree.stamp_ns.toString() !== documented) throw new Error(`stamp_ns ${tree.stamp_ns} != ${documented}`);
    // A tiled map delta (1.3): every tile sent is in the manifest at the same revision and point
    // count, with its points inside the tile; a snapshot sends every manifest tile.
    if (kind === "map_tiles") {
      const rows = new Map(values.payload.manifest.map((r) => [r.tile_key, r]));
      if (rows.size !== values.payload.manifest.length) throw new Error("map_tiles: a manifest tile repeats");
      for (const t of values.payload.tiles) {
        const row = rows.get(t.tile_key);
        if (!row || row.revision !== t.revision || row.n_points !== t.xyz.length) throw new Error(`map_tiles: tile ${t.tile_key} disagrees with the manifest`);
        const index = t.tile_key.split("_").map(Number);
        for (const p of t.xyz) {
          if (p.some((v, a) => Math.floor(v / values.payload.tile_size_m) !== index[a])) throw new Error(`map_tiles: a point of ${t.tile_key} lies outside it`);
        }
      }
      if (values.payload.snapshot && values.payload.tiles.length !== rows.size) throw new Error("map_tiles: a snapshot without every tile");
    }
    // A signed message: Ed25519 over domain + the inner message's exact bytes, then the inner
    // bytes are themselves a message of the documented kind.
    if (doc.verify) {
      const signed = Buffer.concat([Buffer.from(doc.verify.signing_domain_hex, "hex"), Buffer.from(tree.payload.bundle)]);
      if (!verify(null, signed, createPublicKey(doc.verify.public_key_pem), Buffer.from(tree.payload.signature))) throw new Error("Ed25519 signature does not verify");
      const tampered = Buffer.from(signed);
      tampered[tampered.length - 1] ^= 1;
      if (verify(null, tampered, createPublicKey(doc.verify.public_key_pem), Buffer.from(tree.payload.signature))) throw new Error("a tampered bundle verified");
      const inner = decodeEnvelope(tree.payload.bundle);
      if (inner.kind !== doc.verify.inner_kind || !validators[inner.kind](render(inner, false).payload)) throw new Error(`inner message is not a valid ${doc.verify.inner_kind}`);
    }
    passed++;
    console.log(`ok   ${name}: ${kind} decoded and valid`);
  } catch (e) {
    failed++;
    console.log(`FAIL ${name}: ${e.message}`);
  }
}
console.log(`${passed} passed, ${failed} failed`);
process.exit(failed === 0 && passed > 0 ? 0 : 1);
