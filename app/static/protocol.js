/* telecath wire protocol, browser/node mirror of app/protocol/ (normative text: docs/protocol.md).
 * Binary telemetry: 44-byte little-endian head + TLV sections (tag u8, len u16, payload). Unknown tags skipped.
 * JSON messages: one object per text frame, {"v": 1, "type": ...}.
 * tests/protocol/test_js_mirror.py decodes Python-encoded golden frames with this file under node: keep in sync.
 * Works as a classic <script> (window.TelecathProtocol) and as a CommonJS module (require). */
(function (root, factory) {
  const api = factory();
  if (typeof module === "object" && module.exports) module.exports = api;
  else root.TelecathProtocol = api;
})(typeof globalThis !== "undefined" ? globalThis : this, function () {
  "use strict";
  const PROTOCOL_VERSION = 1;
  const TELEMETRY_VERSION = 1;
  const KIND_TELEMETRY = 1;
  const HEAD_SIZE = 44;
  const FLAG_MOVING = 0x0001;
  const FLAG_TIP_VALID = 0x0002;
  const TAG = { FORCE: 0x01, TIP3D: 0x02, SHAPE: 0x03, STAGES: 0x04, VELOCITY: 0x05, MANIP: 0x06, RELAY: 0x10 };
  const SECTION_SIZE = { 0x01: 4, 0x02: 12, 0x04: 8, 0x05: 12, 0x06: 20, 0x10: 32 };
  const SHAPE_HEAD = 18; // f32 quantum, 3 x f32 origin, u16 n
  const KIND_IMAGE = 2;
  const IMAGE_HEAD_SIZE = 37;
  const IMAGE_FLAG_RELAY = 0x0001;
  const MESSAGE_TYPES = [
    "command", "stop", "ping", "pong", "hello", "chart", "status", "event", "error", "link", "drawn", "feedback_mode",
    "join", "welcome", "control", "session",
  ];
  // Required fields per JSON message type (beyond v and type); optional ones have defaults on the Python side.
  const REQUIRED = {
    command: ["seq", "insert_mm_s", "rotate_deg_s", "t_client_ns"],
    stop: ["seq"],
    ping: ["id", "t0_ns"],
    pong: ["id", "t0_ns", "t1_ns", "t2_ns"],
    hello: ["site", "image_size", "fps"],
    chart: ["width", "height", "png_b64"],
    status: ["t_ns", "state"],
    event: ["kind"],
    error: ["code", "detail", "count"],
    link: ["state"],
    drawn: ["frame_id", "t_received_ns", "t_drawn_ns"],
    feedback_mode: ["mode"],
    join: ["token"],
    welcome: ["participant_id", "role", "session"],
    control: ["action"],
    session: ["state"],
  };

  // StatusMsg.state (app.protocol.messages.SurgeryStatus): every field and its JSON type; a sender may leave
  // fields out (they read as the Python defaults). tests/protocol/test_js_mirror.py keeps this in step.
  const STATUS_FIELDS = {
    depth_mm: "number", rotation_deg: "number", insert_mm_s: "number", rotate_deg_s: "number",
    commanded_insert_mm_s: "number", commanded_rotate_deg_s: "number", stopped_reason: "string|null",
    force_n: "number|null", armed: "boolean", disarm_reason: "string", force_limited: "boolean",
    force_limit_n: "number", feedback_mode: "string", frames: "number", images_sent: "number", stereo: "boolean",
    stereo_every: "number", stereo_failures: "number", subscribers: "number", control_clients: "number",
    commands: "number", refused_commands: "number", superseded_commands: "number", bad_messages: "number",
    watchdog_fired: "number", watchdog_ms: "number", holding: "boolean", hold_ms: "number", holds: "number",
    holds_last_minute: "number", hold_limit_ms: "number", late_commands: "number", late_dropped: "number",
    last_command_age_ms: "number|null", last_command_late_ms: "number|null", usual_command_age_ms: "number|null",
    last_command_seq: "number", capture_error: "string|null",
  };

  class ProtocolError extends Error {
    constructor(message, code) {
      super(message);
      this.name = "ProtocolError";
      this.code = code || "malformed";
    }
  }

  function toView(data) {
    if (data instanceof ArrayBuffer) return new DataView(data);
    if (ArrayBuffer.isView(data)) return new DataView(data.buffer, data.byteOffset, data.byteLength);
    throw new ProtocolError("telemetry must be an ArrayBuffer or a typed array", "invalid");
  }

  /** Decode one telemetry frame. Times are Numbers of ns (exact below 2^53 ns, ~104 days of uptime);
   *  pass {bigint: true} for exact BigInts. Throws ProtocolError(code) like app/protocol/telemetry.py. */
  function decodeTelemetry(data, opts) {
    const big = !!(opts && opts.bigint);
    const dv = toView(data);
    const n = dv.byteLength;
    const i64 = (off) => (big ? dv.getBigInt64(off, true) : Number(dv.getBigInt64(off, true)));
    if (n < HEAD_SIZE) throw new ProtocolError(`telemetry frame truncated: ${n} bytes, the head alone is ${HEAD_SIZE}`, "truncated");
    const version = dv.getUint8(0);
    if (version !== TELEMETRY_VERSION) throw new ProtocolError(`telemetry version ${version} is not supported`, "bad_version");
    const kind = dv.getUint8(1);
    if (kind !== KIND_TELEMETRY) throw new ProtocolError(`binary message kind ${kind} is unknown`, "unknown_type");
    const flags = dv.getUint16(2, true);
    const x = dv.getFloat32(32, true);
    const y = dv.getFloat32(36, true);
    const tipValid = (flags & FLAG_TIP_VALID) !== 0;
    if (tipValid && !(Number.isFinite(x) && Number.isFinite(y))) throw new ProtocolError("tip flagged valid but not finite", "out_of_range");
    const t = {
      frame_id: dv.getUint32(4, true),
      t_capture_ns: i64(8),
      t_processed_ns: i64(16),
      t_sent_ns: i64(24),
      tip_px: tipValid ? [x, y] : null,
      speed_px_s: dv.getFloat32(40, true),
      moving: (flags & FLAG_MOVING) !== 0,
      velocity_px_s: null,
      speed_mm_s: null,
      force_n: null,
      tip_mm: null,
      shape: null,
      stages: null,
      manip: null,
      relay: null,
      unknown_sections: [],
      size: n,
    };
    let off = HEAD_SIZE;
    while (off < n) {
      if (n - off < 3) throw new ProtocolError(`section header truncated at byte ${off}`, "truncated");
      const tag = dv.getUint8(off);
      const len = dv.getUint16(off + 1, true);
      off += 3;
      if (off + len > n) throw new ProtocolError(`section 0x${tag.toString(16)} claims ${len} bytes, only ${n - off} left`, "truncated");
      const p = off;
      off += len;
      if (tag in SECTION_SIZE && len !== SECTION_SIZE[tag]) {
        throw new ProtocolError(`section 0x${tag.toString(16)} must be ${SECTION_SIZE[tag]} bytes, got ${len}`, "bad_section");
      }
      switch (tag) {
        case TAG.FORCE:
          t.force_n = dv.getFloat32(p, true);
          break;
        case TAG.TIP3D:
          t.tip_mm = [dv.getFloat32(p, true), dv.getFloat32(p + 4, true), dv.getFloat32(p + 8, true)];
          break;
        case TAG.SHAPE: {
          if (len < SHAPE_HEAD) throw new ProtocolError("shape section truncated", "truncated");
          const quantum = dv.getFloat32(p, true);
          const origin = [dv.getFloat32(p + 4, true), dv.getFloat32(p + 8, true), dv.getFloat32(p + 12, true)];
          const count = dv.getUint16(p + 16, true);
          if (len !== SHAPE_HEAD + 6 * count) throw new ProtocolError(`section 0x3 must be ${SHAPE_HEAD + 6 * count} bytes, got ${len}`, "bad_section");
          const q = new Int16Array(count * 3);
          const points = [];
          for (let i = 0; i < count * 3; i++) q[i] = dv.getInt16(p + SHAPE_HEAD + 2 * i, true);
          for (let i = 0; i < count; i++) {
            points.push([origin[0] + q[3 * i] * quantum, origin[1] + q[3 * i + 1] * quantum, origin[2] + q[3 * i + 2] * quantum]);
          }
          t.shape = { quantum_mm: quantum, origin_mm: origin, q: q, n: count, points_mm: points };
          break;
        }
        case TAG.STAGES:
          t.stages = { t_3d_done_ns: i64(p) };
          break;
        case TAG.VELOCITY: {
          const vx = dv.getFloat32(p, true), vy = dv.getFloat32(p + 4, true), sm = dv.getFloat32(p + 8, true);
          t.velocity_px_s = Number.isNaN(vx) ? null : [vx, vy];
          t.speed_mm_s = Number.isNaN(sm) ? null : sm;
          break;
        }
        case TAG.MANIP:
          t.manip = {
            depth_mm: dv.getFloat32(p, true),
            rotation_deg: dv.getFloat32(p + 4, true),
            last_command_seq: dv.getUint32(p + 8, true),
            t_last_command_applied_ns: i64(p + 12),
          };
          break;
        case TAG.RELAY:
          t.relay = { t_received_ns: i64(p), t_relayed_ns: i64(p + 8), offset_ns: i64(p + 16), offset_error_ns: i64(p + 24) };
          break;
        default:
          t.unknown_sections.push(tag);
      }
    }
    return t;
  }

  /** The binary kind of a message (1 telemetry, 2 image) without decoding it. */
  function peekKind(data) {
    const dv = toView(data);
    if (dv.byteLength < 2) throw new ProtocolError(`binary message of ${dv.byteLength} bytes has no head`, "truncated");
    return dv.getUint8(1);
  }

  /** Decode an image frame (binary kind 2, app/protocol/image_frame.py): head, camera name, optional relay, JPEG. */
  function decodeImageFrame(data, opts) {
    const big = !!(opts && opts.bigint);
    const dv = toView(data);
    const n = dv.byteLength;
    const i64 = (off) => (big ? dv.getBigInt64(off, true) : Number(dv.getBigInt64(off, true)));
    if (n < IMAGE_HEAD_SIZE) throw new ProtocolError(`image frame truncated: ${n} bytes, the head alone is ${IMAGE_HEAD_SIZE}`, "truncated");
    if (dv.getUint8(0) !== 1) throw new ProtocolError(`image frame version ${dv.getUint8(0)} is not supported`, "bad_version");
    if (dv.getUint8(1) !== KIND_IMAGE) throw new ProtocolError(`binary message kind ${dv.getUint8(1)} is not an image frame (2)`, "unknown_type");
    const flags = dv.getUint16(2, true);
    const camLen = dv.getUint8(36);
    if (camLen < 1 || camLen > 32) throw new ProtocolError(`camera name length ${camLen} outside 1..32`, "out_of_range");
    let off = IMAGE_HEAD_SIZE;
    if (n < off + camLen) throw new ProtocolError("image frame truncated inside the camera name", "truncated");
    let camera = "";
    for (let i = 0; i < camLen; i++) camera += String.fromCharCode(dv.getUint8(off + i));
    off += camLen;
    let relay = null;
    if (flags & IMAGE_FLAG_RELAY) {
      if (n < off + 32) throw new ProtocolError("image frame truncated inside the relay block", "truncated");
      relay = { t_received_ns: i64(off), t_relayed_ns: i64(off + 8), offset_ns: i64(off + 16), offset_error_ns: i64(off + 24) };
      off += 32;
    }
    if (n < off + 2 || dv.getUint8(off) !== 0xff || dv.getUint8(off + 1) !== 0xd8) {
      throw new ProtocolError("image frame payload is not a JPEG (no FF D8 start marker)", "bad_jpeg");
    }
    const width = dv.getUint16(32, true), height = dv.getUint16(34, true);
    if (width === 0 || height === 0) throw new ProtocolError(`image size ${width}x${height} is empty`, "out_of_range");
    return {
      kind: KIND_IMAGE, frame_id: dv.getUint32(4, true), t_capture_ns: i64(8), t_encoded_ns: i64(16), t_sent_ns: i64(24),
      width, height, camera, relay, jpeg: new Uint8Array(dv.buffer, dv.byteOffset + off, n - off),
    };
  }

  /** Decode any binary message: telemetry (kind 1) or image frame (kind 2); the result has ``kind``. */
  function decodeBinary(data, opts) {
    const kind = peekKind(data);
    if (kind === KIND_IMAGE) return decodeImageFrame(data, opts);
    const t = decodeTelemetry(data, opts);
    t.kind = KIND_TELEMETRY;
    return t;
  }

  /** Encode a telemetry object (the shape decodeTelemetry returns; times Number or BigInt). For tools/tests. */
  function encodeTelemetry(t) {
    const sections = [];
    const sec = (tag, size, fill) => {
      const b = new DataView(new ArrayBuffer(3 + size));
      b.setUint8(0, tag);
      b.setUint16(1, size, true);
      fill(b, 3);
      sections.push(b.buffer);
    };
    const big = (v) => BigInt(typeof v === "bigint" ? v : Math.round(v));
    if (t.force_n != null) sec(TAG.FORCE, 4, (b, o) => b.setFloat32(o, t.force_n, true));
    if (t.tip_mm != null) sec(TAG.TIP3D, 12, (b, o) => t.tip_mm.forEach((v, i) => b.setFloat32(o + 4 * i, v, true)));
    if (t.shape != null) {
      const s = t.shape, count = s.q.length / 3;
      sec(TAG.SHAPE, SHAPE_HEAD + 6 * count, (b, o) => {
        b.setFloat32(o, s.quantum_mm, true);
        s.origin_mm.forEach((v, i) => b.setFloat32(o + 4 + 4 * i, v, true));
        b.setUint16(o + 16, count, true);
        for (let i = 0; i < s.q.length; i++) b.setInt16(o + SHAPE_HEAD + 2 * i, s.q[i], true);
      });
    }
    if (t.stages != null) sec(TAG.STAGES, 8, (b, o) => b.setBigInt64(o, big(t.stages.t_3d_done_ns), true));
    if (t.velocity_px_s != null || t.speed_mm_s != null) {
      sec(TAG.VELOCITY, 12, (b, o) => {
        const v = t.velocity_px_s || [NaN, NaN];
        b.setFloat32(o, v[0], true);
        b.setFloat32(o + 4, v[1], true);
        b.setFloat32(o + 8, t.speed_mm_s == null ? NaN : t.speed_mm_s, true);
      });
    }
    if (t.manip != null) {
      const m = t.manip;
      sec(TAG.MANIP, 20, (b, o) => {
        b.setFloat32(o, m.depth_mm, true);
        b.setFloat32(o + 4, m.rotation_deg, true);
        b.setUint32(o + 8, m.last_command_seq, true);
        b.setBigInt64(o + 12, big(m.t_last_command_applied_ns), true);
      });
    }
    if (t.relay != null) {
      const r = t.relay;
      sec(TAG.RELAY, 32, (b, o) => {
        b.setBigInt64(o, big(r.t_received_ns), true);
        b.setBigInt64(o + 8, big(r.t_relayed_ns), true);
        b.setBigInt64(o + 16, big(r.offset_ns), true);
        b.setBigInt64(o + 24, big(r.offset_error_ns), true);
      });
    }
    const total = HEAD_SIZE + sections.reduce((a, s) => a + s.byteLength, 0);
    const out = new Uint8Array(total);
    const dv = new DataView(out.buffer);
    dv.setUint8(0, TELEMETRY_VERSION);
    dv.setUint8(1, KIND_TELEMETRY);
    dv.setUint16(2, (t.moving ? FLAG_MOVING : 0) | (t.tip_px ? FLAG_TIP_VALID : 0), true);
    dv.setUint32(4, t.frame_id, true);
    dv.setBigInt64(8, big(t.t_capture_ns), true);
    dv.setBigInt64(16, big(t.t_processed_ns), true);
    dv.setBigInt64(24, big(t.t_sent_ns), true);
    dv.setFloat32(32, t.tip_px ? t.tip_px[0] : NaN, true);
    dv.setFloat32(36, t.tip_px ? t.tip_px[1] : NaN, true);
    dv.setFloat32(40, t.speed_px_s, true);
    let off = HEAD_SIZE;
    for (const s of sections) {
      out.set(new Uint8Array(s), off);
      off += s.byteLength;
    }
    return out;
  }

  /** Parse a JSON message; checks the version, the type tag and the required fields (the server validates fully). */
  function parseMessage(text) {
    let m;
    try {
      m = JSON.parse(text);
    } catch (e) {
      throw new ProtocolError(`not JSON: ${e.message}`, "bad_json");
    }
    if (m === null || typeof m !== "object" || Array.isArray(m)) throw new ProtocolError("a message must be a JSON object", "bad_json");
    if (!MESSAGE_TYPES.includes(m.type)) throw new ProtocolError(`unknown message type ${JSON.stringify(m.type)}`, "unknown_type");
    if ((m.v === undefined ? PROTOCOL_VERSION : m.v) !== PROTOCOL_VERSION) throw new ProtocolError(`protocol version ${m.v} is not supported`, "bad_version");
    for (const f of REQUIRED[m.type]) if (!(f in m)) throw new ProtocolError(`${m.type}: field '${f}' is missing`, "invalid");
    return m;
  }

  // When frame f was captured, on the operation site's clock: t_capture + RELAY offset, or null for a frame not
  // relayed or relayed before the clocks were synchronised (offset_error_ns -1). Mirrors
  // app.protocol.telemetry.capture_on_operation_clock (tests/protocol/test_js_mirror.py); Numbers or BigInts.
  function captureOnOperationClock(f) {
    const r = f.relay;
    if (!r || r.offset_error_ns < 0) return null;
    return f.t_capture_ns + r.offset_ns;
  }

  const int = (v) => Math.round(Number(v));
  const msg = (type, fields) => JSON.stringify(Object.assign({ v: PROTOCOL_VERSION, type: type }, fields));
  const makeCommand = (seq, insertMmS, rotateDegS, tClientNs, source, deadman) =>
    msg("command", {
      seq: seq, insert_mm_s: +insertMmS, rotate_deg_s: +rotateDegS, t_client_ns: int(tClientNs), source: source || "keyboard",
      deadman: deadman === undefined ? true : !!deadman,
    });
  const makeStop = (seq, reason, tClientNs) => msg("stop", { seq: seq, reason: reason || "operator stop", t_client_ns: int(tClientNs || 0) });
  const makePing = (id, t0Ns) => msg("ping", { id: id, t0_ns: int(t0Ns) });
  const makeDrawn = (frameId, tReceivedNs, tDrawnNs, offsetNs, offsetErrorNs, mode) =>
    msg("drawn", { frame_id: frameId, t_received_ns: int(tReceivedNs), t_drawn_ns: int(tDrawnNs), offset_ns: int(offsetNs || 0), offset_error_ns: int(offsetErrorNs || 0), mode: mode || "coordinates" });
  const makeFeedbackMode = (mode) => msg("feedback_mode", { mode: mode });
  const makeJoin = (token, name) => msg("join", { token: token, name: name || "" });
  const makeControl = (action, target) => msg("control", target == null ? { action: action } : { action: action, target: target });

  return {
    PROTOCOL_VERSION, TELEMETRY_VERSION, KIND_TELEMETRY, KIND_IMAGE, HEAD_SIZE, IMAGE_HEAD_SIZE, FLAG_MOVING, FLAG_TIP_VALID,
    TAG, MESSAGE_TYPES, REQUIRED, STATUS_FIELDS, ProtocolError, decodeTelemetry, decodeImageFrame, decodeBinary, peekKind, encodeTelemetry,
    parseMessage, makeCommand, makeStop, makePing, makeDrawn, makeFeedbackMode, makeJoin, makeControl,
    captureOnOperationClock,
  };
});
