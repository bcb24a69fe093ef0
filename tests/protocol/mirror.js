// Runs app/static/protocol.js under node for tests/protocol/test_js_mirror.py.
// stdin: {"frames": [hex], "bad": [hex], "images": [hex]}; stdout: what the JS side made of them.
"use strict";
const P = require(process.argv[2]);
const input = JSON.parse(require("fs").readFileSync(0, "utf8"));
const hex = (h) => Uint8Array.from(Buffer.from(h, "hex"));
const toHex = (u8) => Buffer.from(u8).toString("hex");
const plain = (v) => JSON.parse(JSON.stringify(v, (k, x) => (typeof x === "bigint" ? x.toString() : ArrayBuffer.isView(x) ? Array.from(x) : x)));
const code = (fn) => { try { fn(); return null; } catch (e) { return e.code || String(e); } };
const out = {
  decoded: input.frames.map((h) => plain(P.decodeTelemetry(hex(h), { bigint: true }))),
  decodedNumber: input.frames.map((h) => plain(P.decodeTelemetry(hex(h)))),
  reencoded: input.frames.map((h) => toHex(P.encodeTelemetry(P.decodeTelemetry(hex(h), { bigint: true })))),
  badCodes: input.bad.map((h) => code(() => P.decodeTelemetry(hex(h)))),
  images: input.images.map((h) => { const f = P.decodeBinary(hex(h), { bigint: true }); f.jpeg = toHex(f.jpeg); return plain(f); }),
  captures: input.frames.map((h) => { const c = P.captureOnOperationClock(P.decodeTelemetry(hex(h), { bigint: true })); return c === null ? null : c.toString(); }),
  capturesNumber: input.frames.map((h) => P.captureOnOperationClock(P.decodeTelemetry(hex(h)))),
  types: P.MESSAGE_TYPES,
  required: P.REQUIRED,
  statusFields: P.STATUS_FIELDS,
  made: [
    P.makeCommand(7, 2.5, -30, 1234567890123, "gamepad", false),
    P.makeStop(8, "operator stop (Space)", 99),
    P.makePing(9, 1.7e18),
    P.makeDrawn(10, 1.7e18 + 512, 1.7e18 + 4096, -1.7e18, 3000),
    P.makeFeedbackMode("images"),
    P.makeJoin("0123456789abcdef0123", "Dr. J"),
    P.makeControl("grant", "p1"),
  ],
  parseCodes: ["{", "[]", '{"type":"nope"}', '{"type":"ping","v":2,"id":1,"t0_ns":0}', '{"type":"ping","v":1}'].map(
    (t) => code(() => P.parseMessage(t))),
};
process.stdout.write(JSON.stringify(out));
