// freezeframe camera page: this browser becomes one camera of the rig (docs/web.md).
//
// The page only stamps and applies: it stamps t0 and t3 of each clock exchange with its clock
// (performance.timeOrigin + performance.now(), in integer microseconds), the gateway stamps t1 and
// t2 with the host's time and runs the estimator, and tells the page its offset
// (host = local + host_from_local_us). On a trigger the page captures at the instant, on its own
// clock, and uploads the JPEG with its timing evidence. Messages: protocol/messages.py, section
// "web camera". No code from anywhere else.
"use strict";

(() => {
  const PAGE_VERSION = 1;      // protocol/messages.py WEB_PROTOCOL_VERSION
  const SCHEMA_VERSION = 1;    // protocol/constants.py SCHEMA_VERSION
  const EXCHANGE_TIMEOUT_MS = 500;
  const WATCHDOG_MS = 20000;   // no message for this long while the rig is up: the link is dead
  const TEST = window.FF_TEST || {};   // set by the browser test before the page loads
  const $ = (id) => document.getElementById(id);
  const params = new URLSearchParams(location.search);
  const captureOverride = ["auto", "still", "stream"].includes(params.get("capture")) ? params.get("capture") : "";

  const ff = window.freezeframe = {
    version: TEST.pageVersion ?? PAGE_VERSION,
    state: "loading", cam: sessionStorage.getItem("ff.cam") || "", token: sessionStorage.getItem("ff.token") || "",
    welcome: null, rigUp: false, rigText: "", sync: null, camera: null, cameraError: "", activity: null,
    pending: {}, uploading: null, fatal: null, lost: 0, uploads: 0, reconnects: 0, everConnected: false,
    history: [], results: [], debug: Object.assign({}, TEST.debug || {}),
    previews: 0, lock: {}, settingsReplies: [], uploadTimes: {},
  };

  const localUs = () => Math.round((performance.timeOrigin + performance.now()) * 1000);
  const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
  const ms = (us, digits = 3) => (us / 1000).toFixed(digits);

  // -- display ---------------------------------------------------------------------------
  function event(text, kind = "") {
    const li = document.createElement("li");
    li.textContent = `${new Date().toISOString().slice(11, 23)} ${text}`;
    if (kind) li.className = kind;
    const ol = $("history");
    ol.insertBefore(li, ol.firstChild);
    while (ol.children.length > 14) ol.removeChild(ol.lastChild);
    ff.history.push({ t: Date.now(), state: ff.state, text });
  }

  function showMessage(text) {
    const m = $("message");
    m.hidden = !text;
    m.textContent = text || "";
  }

  function base() {
    if (ff.fatal) return ["refused", "refused by the gateway", "err", "this page does not reconnect by itself"];
    if (!ws || ws.readyState !== WebSocket.OPEN || !ff.welcome) {
      return ff.everConnected ? ["reconnecting", "reconnecting\u2026", "warn", "the connection to the gateway was lost; retrying"]
        : ["connecting", "connecting\u2026", "busy", `connecting to the gateway at ${location.host}`];
    }
    if (!ff.camera) {
      return ff.cameraError ? ["no-camera", "no camera", "err", "this page is connected but has no camera"]
        : ["camera", "starting the camera\u2026", "busy", "allow the camera when the browser asks"];
    }
    if (!ff.rigUp) return ["waiting", "connected: waiting for the rig", "warn", ff.rigText];
    if (!ff.sync) return ["synchronising", "synchronising the clock\u2026", "busy", "measuring this phone's clock against the host's"];
    return ["synchronised", `synchronised \u00b1${ms(ff.sync.uncertainty_us)} ms`, "ok",
      `camera ${ff.cam} is one of the rig's cameras: aim and hold still`];
  }

  let shown = "";
  function refresh() {
    let [name, text, kind, detail] = base();
    if (name === "synchronised" && ff.activity) ({ name, text, kind, detail } = ff.activity);
    ff.state = name;
    const el = $("state");
    el.textContent = text;
    el.className = `pill ${kind}`;
    $("detail").textContent = detail || "";
    if (name !== shown) {
      shown = name;
      event(text, kind === "ok" ? "ok" : kind === "err" ? "err" : kind === "warn" ? "warn" : "");
    }
    $("cam").textContent = ff.cam || "\u2026";
    document.title = `${ff.cam || "freezeframe"}: ${text}`;
  }

  function activity(name, text, kind, detail = "") {
    ff.activity = name ? { name, text, kind, detail } : null;
    refresh();
  }

  // -- the WebSocket ---------------------------------------------------------------------
  let ws = null;
  let backoffMs = 500;
  let lastRxMs = 0;
  let reconnectTimer = null;

  function send(obj) {
    if (!ws || ws.readyState !== WebSocket.OPEN) return false;
    ws.send(JSON.stringify({ v: SCHEMA_VERSION, ...obj }));
    return true;
  }

  function pageEvent(level, code, message) {
    send({ type: "web_page_event", level, code, message: message.slice(0, 4000) });
  }

  // A photo's or a clip's capture failed: say so on the page and to the gateway's log.
  function captureFailed(what, shot, e) {
    $("countdown").hidden = true;
    const text = `${what} of shot ${shot} failed: ${e.message}`;
    activity("failed", "capture failed", "err", text);
    pageEvent("error", "capture-failed", text);
  }

  function connect() {
    clearTimeout(reconnectTimer);
    reconnectTimer = null;
    if (ff.fatal || ws) return;
    const sock = new WebSocket(`${location.protocol === "https:" ? "wss:" : "ws:"}//${location.host}/ws`);
    sock.binaryType = "arraybuffer";
    ws = sock;
    refresh();
    sock.onopen = () => {
      backoffMs = 500;
      lastRxMs = performance.now();
      sock.send(JSON.stringify({
        v: SCHEMA_VERSION, type: "web_hello", page_version: ff.version, resume_cam: ff.cam, token: ff.token,
        pending: Object.keys(ff.pending), user_agent: navigator.userAgent.slice(0, 400),
        caps: { image_capture: "ImageCapture" in window,
          video_frame_callback: "requestVideoFrameCallback" in HTMLVideoElement.prototype,
          cross_origin_isolated: !!window.crossOriginIsolated },
      }));
    };
    sock.onmessage = (ev) => {
      const t3 = localUs();   // first thing: t3 of a clock reply
      lastRxMs = performance.now();
      if (sock === ws) onMessage(ev.data, t3);
    };
    sock.onerror = () => {};   // onclose follows with the reason
    sock.onclose = (ev) => onClose(sock, ev);
  }

  function onClose(sock, ev) {
    if (sock !== ws) return;
    ws = null;
    ff.welcome = null;
    ff.sync = null;
    for (const s of Object.keys(ff.pending)) ff.pending[s].inFlight = false;
    const reason = ev.reason ? ` (${ev.reason})` : "";
    if (ff.activity && ff.activity.name !== "interrupted") ff.activity = null;   // stale after a reconnect
    if (ff.uploading) {
      const text = `Connection lost during the upload of shot ${ff.uploading.shot}: the photo is kept and sent again after reconnecting.`;
      showMessage(text);
      event(text, "warn");
      ff.uploading = null;
      ff.activity = { name: "interrupted", text: "upload interrupted", kind: "warn", detail: text };
    }
    if (ev.code === 4003) {   // another page with this page's id and token connected: a duplicated tab
      sessionStorage.removeItem("ff.cam");
      sessionStorage.removeItem("ff.token");
      ff.fatal = `Camera ${ff.cam} is now used by another page of this browser (a duplicated tab?). ` +
        "Reload this page to join as a new camera.";
    }
    if (ev.code === 4001 || ev.code === 4002 || ff.fatal) {
      ff.fatal = ff.fatal || `The gateway closed the connection${reason}.`;
      showMessage(ff.fatal);
      refresh();
      return;
    }
    if (ev.code === 1009) showMessage(`The gateway refused a message as too large${reason}.`);
    ff.reconnects += 1;
    event(`disconnected (code ${ev.code}${reason}); reconnecting in ${(backoffMs / 1000).toFixed(1)} s`, "warn");
    reconnectTimer = setTimeout(connect, backoffMs);
    backoffMs = Math.min(backoffMs * 2, 5000);
    refresh();
  }

  function onMessage(data, t3) {
    if (typeof data !== "string") return;
    let msg;
    try { msg = JSON.parse(data); } catch (e) { return; }
    if (msg.v !== SCHEMA_VERSION) {
      ff.fatal = `The gateway speaks message version ${msg.v}, this page ${SCHEMA_VERSION}: reload the page.`;
      showMessage(ff.fatal);
      ws.close();
      return;
    }
    switch (msg.type) {
      case "web_welcome": onWelcome(msg); break;
      case "web_rig":
        ff.rigUp = msg.up; ff.rigText = msg.message;
        $("rig").textContent = msg.message;
        if (!msg.up) ff.sync = null;
        refresh();
        break;
      case "web_burst": runBurst(msg.count, msg.gap_ms); break;
      case "web_clock_reply": if (waiting && waiting.seq === msg.seq) waiting.resolve({ t3 }); break;
      case "web_sync": onSync(msg); break;
      case "web_shoot": onShoot(msg); break;
      case "web_upload_state": onUploadState(msg); break;
      case "web_result": onResult(msg); break;
      case "web_preview_request": onPreviewRequest(msg); break;
      case "web_camera_settings": onCameraSettings(msg); break;
      case "web_error":
        showMessage(msg.message);
        event(msg.message, "err");
        if (msg.fatal) ff.fatal = msg.message;
        refresh();
        break;
      default: break;
    }
  }

  function onWelcome(m) {
    ff.welcome = m;
    ff.everConnected = true;
    if (ff.cam && ff.cam !== m.cam) event(`this page is now camera ${m.cam} (was ${ff.cam})`, "warn");
    ff.cam = m.cam; ff.token = m.token;
    sessionStorage.setItem("ff.cam", m.cam);
    sessionStorage.setItem("ff.token", m.token);
    if (ff.activity && ff.activity.name === "interrupted") showMessage("");
    event(`connected to gateway ${m.gateway} as ${m.cam}`);
    refresh();
    startCamera();
  }

  setInterval(() => {
    if (ws && ws.readyState === WebSocket.OPEN && ff.rigUp && ff.camera && performance.now() - lastRxMs > WATCHDOG_MS) {
      event("no word from the gateway for 20 s: reconnecting", "warn");
      ws.close();
    }
  }, 1000);

  // -- clock -----------------------------------------------------------------------------
  let seq = 0;
  let waiting = null;
  let burstRunning = false;

  async function runBurst(count, gapMs) {
    if (burstRunning) return;
    burstRunning = true;
    const sock = ws;
    let lastSeq = 0;
    let lastDone = false;
    try {
      for (let i = 0; i < count && ws === sock; i += 1) {
        const s = (seq += 1);
        lastSeq = s;
        const reply = await new Promise((resolve) => {
          waiting = { seq: s, resolve };
          setTimeout(() => { if (waiting && waiting.seq === s) { waiting = null; resolve(null); } }, EXCHANGE_TIMEOUT_MS);
          const t0 = localUs();
          sock.send(`{"v":${SCHEMA_VERSION},"type":"web_clock_request","seq":${s},"t0_local_us":${t0}}`);
        });
        waiting = null;
        lastDone = !!reply;
        if (reply) send({ type: "web_clock_done", seq: s, t3_local_us: reply.t3, burst_end: i === count - 1 });
        else ff.lost += 1;
        await sleep(gapMs);
      }
      if (!lastDone && lastSeq) send({ type: "web_clock_done", seq: lastSeq, t3_local_us: 0, burst_end: true });
    } finally {
      burstRunning = false;
    }
  }

  function onSync(m) {
    const first = !ff.sync;
    ff.sync = m;
    $("clock").textContent = `offset ${ms(m.host_from_local_us)} ms \u00b1 ${ms(m.uncertainty_us)} ms, delay ` +
      `${ms(m.delay_us)} ms, ${m.samples} samples${m.lost ? `, ${m.lost} lost` : ""}`;
    if (first) event(`clock synchronised: \u00b1${ms(m.uncertainty_us)} ms`, "ok");
    refresh();
    // photos kept across a reconnect go out once the clock is measured again
    if (!ff.uploading) {
      const shot = Object.keys(ff.pending).find((s) => !ff.pending[s].inFlight);
      if (shot) beginUpload(shot);
    }
  }

  // -- camera ----------------------------------------------------------------------------
  const frames = [];   // the latest video frames: {local_us, source, n}
  let grab = null;     // set while a stream capture waits for the frame at the instant
  let frameGen = 0;
  ff.frames = frames;

  function cameraErrorText(e) {
    const name = e && e.name;
    if (name === "NotAllowedError" || name === "SecurityError") {
      return ["camera-denied", "Camera permission denied: this phone cannot be a camera of the rig until you allow " +
        "it. Allow the camera for this site (the camera icon in the address bar, or the browser's site settings), " +
        "then press \u201cStart the camera\u201d."];
    }
    if (name === "NotFoundError" || name === "OverconstrainedError") return ["no-camera", "No camera found on this device."];
    if (name === "NotReadableError" || name === "AbortError") {
      return ["camera-busy", "The camera could not start: another app may be using it. Close it and press \u201cStart the camera\u201d."];
    }
    return ["camera-error", `The camera could not start: ${name || "error"}: ${e && e.message}`];
  }

  function cameraFailed(code, text, e) {
    ff.camera = null;
    ff.cameraError = text;
    showMessage(text);
    $("nocam").hidden = false;
    $("retry").hidden = false;
    $("camera").textContent = "none";
    send({ type: "web_camera", ok: false, size_wh: [], label: "", error: e ? `${e.name}: ${e.message}` : code });
    pageEvent("error", code, text);
    refresh();
  }

  function reportCamera() {
    if (!ff.camera) return;
    send({ type: "web_camera", ok: true, size_wh: ff.camera.size, label: ff.camera.label.slice(0, 200), error: "" });
    $("camera").textContent = `${ff.camera.size[0]}\u00d7${ff.camera.size[1]} ${ff.camera.label}` +
      ` (${ff.imageCapture ? "takePhoto available" : "video frames only"}` +
      `${captureOverride ? `, capture=${captureOverride}` : ""})`;
    refresh();
  }

  async function startCamera() {
    const live = ff.stream && ff.stream.getVideoTracks().some((t) => t.readyState === "live");
    if (live) { reportCamera(); return; }
    if (!window.isSecureContext || !navigator.mediaDevices || !navigator.mediaDevices.getUserMedia) {
      cameraFailed("no-camera-api", "This browser gives this page no camera access: open the https:// address that " +
        "the gateway printed (camera access needs a secure page).");
      return;
    }
    ff.cameraError = "";
    refresh();
    const ideal = ff.welcome ? ff.welcome.ideal_size_wh : [1920, 1080];
    let stream;
    try {
      stream = await navigator.mediaDevices.getUserMedia({
        audio: false,
        video: { facingMode: { ideal: "environment" }, width: { ideal: ideal[0] }, height: { ideal: ideal[1] } },
      });
    } catch (e) {
      const [code, text] = cameraErrorText(e);
      cameraFailed(code, text, e);
      return;
    }
    ff.stream = stream;
    const track = stream.getVideoTracks()[0];
    track.addEventListener("ended", () => {
      if (ff.stream !== stream) return;
      ff.camera = null;
      ff.activity = null;
      event("the camera stopped (screen locked, or taken by another app)", "warn");
      send({ type: "web_camera", ok: false, size_wh: [], label: "", error: "the camera stopped" });
      refresh();
    });
    const v = $("preview");
    v.srcObject = stream;
    try { await v.play(); } catch (e) { /* autoplay of a muted stream: allowed */ }
    ff.imageCapture = "ImageCapture" in window ? new window.ImageCapture(track) : null;
    startFrameClock(v);
    if (ff.welcome && ff.welcome.capture === "clip") startRing(v);
    const s = track.getSettings();
    ff.camera = { size: [s.width || v.videoWidth, s.height || v.videoHeight], label: track.label || "" };
    $("nocam").hidden = true;
    $("retry").hidden = true;
    showMessage("");
    event(`camera on: ${ff.camera.size[0]}\u00d7${ff.camera.size[1]}`);
    reportCamera();
  }

  function startFrameClock(v) {
    // once per stream: a new srcObject may drop the callbacks registered for the old one
    if (!("requestVideoFrameCallback" in HTMLVideoElement.prototype)) return;
    const gen = (frameGen += 1);
    const cb = (now, md) => {
      if (gen !== frameGen) return;
      const hasCapture = typeof md.captureTime === "number";
      const f = { local_us: Math.round((performance.timeOrigin + (hasCapture ? md.captureTime : now)) * 1000),
        source: hasCapture ? "captureTime" : "presentation", n: md.presentedFrames };
      frames.push(f);
      if (frames.length > 16) frames.shift();
      if (grab) grab(f, v);
      if (ring.on) ringGrab(v, now, md);
      v.requestVideoFrameCallback(cb);
    };
    v.requestVideoFrameCallback(cb);
  }

  function framePeriodUs() {
    const d = [];
    for (let i = 1; i < frames.length; i += 1) d.push(frames[i].local_us - frames[i - 1].local_us);
    d.sort((a, b) => a - b);
    return d.length ? Math.max(1000, d[Math.floor(d.length / 2)]) : 33333;
  }

  // -- capture ---------------------------------------------------------------------------
  async function sleepUntilLocal(targetUs) {
    for (;;) {
      const leftMs = (targetUs - localUs()) / 1000;
      if (leftMs <= 25) break;   // a timer can fire late on a busy phone: spin the last 25 ms
      await sleep(Math.min(leftMs - 20, 250));
    }
    while (localUs() < targetUs) { /* spin the last milliseconds */ }
    return localUs() - targetUs;
  }

  function wallMinusPerfUs() {
    // Date.now() ticks once a millisecond: right after a tick the wall clock is the new value.
    const vals = [];
    let prev = Date.now();
    const end = performance.now() + 30;
    while (performance.now() < end && vals.length < 3) {
      const p = localUs();
      const d = Date.now();
      if (d !== prev) { vals.push(d * 1000 - p); prev = d; }
    }
    return vals.length ? Math.round(vals.reduce((a, b) => a + b, 0) / vals.length) : null;
  }

  async function captureStill(targetUs) {
    const wake = await sleepUntilLocal(targetUs);
    const called = localUs();
    const photo = await ff.imageCapture.takePhoto();
    const resolved = localUs();
    const bmp = await createImageBitmap(photo);
    return { mode: "still", frame_local_us: called, wake_late_us: wake, image: bmp, original: photo,
      evidence: { still_called_local_us: called, still_resolved_local_us: resolved, still_type: photo.type,
        still_bytes: photo.size, note: "the exposure lies between still_called and still_resolved" } };
  }

  function captureStream(targetUs) {
    const period = framePeriodUs();
    return new Promise((resolve, reject) => {
      const canvases = [0, 1, 2].map(() => document.createElement("canvas"));
      const cands = [];
      let k = 0;
      const finish = () => {
        grab = null;
        if (!cands.length) { reject(new Error("no video frame arrived near the instant")); return; }
        cands.sort((a, b) => Math.abs(a.f.local_us - targetUs) - Math.abs(b.f.local_us - targetUs));
        const best = cands[0];
        resolve({ mode: "stream", frame_local_us: best.f.local_us, wake_late_us: 0, image: best.c,
          evidence: { frame_time_source: best.f.source, frame_period_us: period, presented_frames: best.f.n,
            candidates_minus_target_us: cands.map((x) => x.f.local_us - targetUs) } });
      };
      const timer = setTimeout(finish, Math.max(0, (targetUs - localUs()) / 1000) + 2000);
      grab = (f, v) => {
        if (f.local_us < targetUs - 1.5 * period) return;
        const c = canvases[k % 3];
        k += 1;
        c.width = v.videoWidth; c.height = v.videoHeight;
        c.getContext("2d").drawImage(v, 0, 0);
        cands.push({ f, c });
        if (cands.length > 3) cands.shift();
        if (f.local_us >= targetUs) { clearTimeout(timer); finish(); }
      };
    });
  }

  async function toJpeg(r, quality, maxWidth) {
    const w0 = r.image.width; const h0 = r.image.height;
    const scale = maxWidth && w0 > maxWidth ? maxWidth / w0 : 1;
    if (r.original && r.original.type === "image/jpeg" && scale === 1) return { blob: r.original, w: w0, h: h0 };
    const c = document.createElement("canvas");
    c.width = Math.round(w0 * scale); c.height = Math.round(h0 * scale);
    c.getContext("2d").drawImage(r.image, 0, 0, c.width, c.height);
    const blob = await new Promise((res) => c.toBlob(res, "image/jpeg", Math.min(1, Math.max(0.01, quality / 100))));
    if (!blob) throw new Error("JPEG encoding failed");
    return { blob, w: c.width, h: c.height };
  }

  let countdownTimer = null;
  function countdown(targetUs) {
    const el = $("countdown");
    clearInterval(countdownTimer);
    el.hidden = false;
    const tick = () => {
      const left = (targetUs - localUs()) / 1e6;
      const text = left > 0 ? `${left.toFixed(1)} s` : "now";
      if (el.textContent !== text) el.textContent = text;   // a layout and paint only when it changes
      if (left <= 0) clearInterval(countdownTimer);
    };
    tick();
    countdownTimer = setInterval(tick, 50);
  }

  async function onShoot(m) {
    if (!ff.camera) { pageEvent("error", "no-camera", `trigger of shot ${m.shot} arrived but the page has no camera`); return; }
    if (m.capture === "clip") { onClipShoot(m); return; }
    const wanted = captureOverride || m.capture;
    const mode = wanted === "stream" || !ff.imageCapture ? "stream" : "still";
    const targetUs = m.capture_at_us - m.host_from_local_us;
    $("shot").textContent = `${m.shot} (${mode === "still" ? "takePhoto" : "video frame"})`;
    $("result").hidden = true;
    activity("armed", "countdown to the instant", "warn", `shot ${m.shot}: hold still`);
    countdown(targetUs);
    let r;
    try {
      if (mode === "still") {
        try {
          r = await captureStill(targetUs);
        } catch (e) {
          pageEvent("warning", "still-failed", `takePhoto failed (${e.name}: ${e.message}); using the video frame`);
          r = await captureStream(targetUs);
          r.evidence.still_error = `${e.name}: ${e.message}`;
        }
      } else {
        r = await captureStream(targetUs);
      }
    } catch (e) {
      captureFailed("capture", m.shot, e);
      return;
    }
    $("countdown").hidden = true;
    const wall = wallMinusPerfUs();
    let jpeg;
    try {
      jpeg = await toJpeg(r, m.jpeg_quality, m.max_width);
    } catch (e) {
      activity("failed", "capture failed", "err", e.message);
      pageEvent("error", "jpeg-failed", `shot ${m.shot}: ${e.message}`);
      return;
    }
    let blob = jpeg.blob;
    if (ff.debug.padUploadBytes) {   // test hook: an oversized upload
      blob = new Blob([blob, new Uint8Array(ff.debug.padUploadBytes)], { type: "image/jpeg" });
      ff.debug.padUploadBytes = 0;
    }
    const photo = $("photo");
    photo.src = URL.createObjectURL(jpeg.blob);
    photo.hidden = false;
    ff.pending[m.shot] = {
      blob, attempts: 0, inFlight: false,
      begin: { shot: m.shot, image_size_wh: [jpeg.w, jpeg.h], capture_mode: r.mode, capture_at_us: m.capture_at_us,
        frame_local_us: r.frame_local_us, target_local_us: targetUs, wake_late_us: Math.max(0, r.wake_late_us),
        host_from_local_us: m.host_from_local_us,
        evidence: { ...r.evidence, requested_capture: wanted, jpeg_quality: m.jpeg_quality, wall_minus_perf_us: wall,
          frame_minus_target_us: r.frame_local_us - targetUs, page_version: ff.version,
          cross_origin_isolated: !!window.crossOriginIsolated } },
    };
    activity("captured", "captured", "ok",
      `shot ${m.shot}: ${jpeg.w}\u00d7${jpeg.h}, ${(blob.size / 1024).toFixed(0)} KiB, ` +
      `${ms(r.frame_local_us - targetUs)} ms from the instant`);
    if (ff.debug.delayUploadMs) await sleep(ff.debug.delayUploadMs);   // test hook: time to look at "captured"
    beginUpload(m.shot);
  }

  // -- clips (capture: clip, docs/clips.md) ------------------------------------------------
  // A ring of the stream's recent frames as JPEG blobs, each stamped on the page's clock; on a clip
  // trigger the page waits for the after-window and sends the window's frames (web_clip_begin, then
  // the JPEGs back to back as binary messages). The ring runs once the gateway says capture "clip"
  // or a clip shot came (encoding every frame costs a phone's CPU: a page of a still rig does not).
  const RING_SPAN_US = 2000000;    // kept this long: the default 1 s before-window and a trigger's lead
  const RING_MAX_FRAMES = 600;
  const RING_IN_FLIGHT = 3;        // JPEG encodes at once; a frame that comes meanwhile is skipped (counted)
  const ring = { on: false, frames: [], bytes: 0, inFlight: 0, grabs: 0, skipped: 0, evicted: 0, failed: 0,
    encodeMs: [], spanUs: RING_SPAN_US, holds: new Map(), canvas: null, startedUs: 0, timer: null };
  ff.ring = ring;
  const hasFrameCallback = "requestVideoFrameCallback" in HTMLVideoElement.prototype;
  const toLocalUs = (perfMs) => Math.round((performance.timeOrigin + perfMs) * 1000);

  function startRing(v) {
    if (ring.on) return;
    ring.on = true;
    ring.startedUs = localUs();
    event(`recording a ring of video frames for clips${hasFrameCallback ? "" : " (no requestVideoFrameCallback: " +
      "frames stamped at the grab)"}`);
    if (!hasFrameCallback) {   // grab at the stream's rate: a frame may repeat or be missed, stamped at the grab
      const fps = (ff.stream && ff.stream.getVideoTracks()[0].getSettings().frameRate) || 30;
      ring.timer = setInterval(() => ringGrab(v, performance.now(), null), 1000 / fps);
    }
  }

  function ringPeriodUs() {
    const f = ring.frames;
    const d = [];
    for (let i = Math.max(1, f.length - 16); i < f.length; i += 1) d.push(f[i].local_us - f[i - 1].local_us);
    d.sort((a, b) => a - b);
    return d.length ? Math.max(1000, d[Math.floor(d.length / 2)]) : 33333;
  }

  function clipStamp(now, md, periodUs) {
    // The frame's capture on the page's clock: the camera's own time where the browser gives it;
    // else when it will be shown (captured before that: a frame period's uncertainty); else the grab.
    if (md && typeof md.captureTime === "number") return { us: toLocalUs(md.captureTime), source: "captureTime", unc: 0 };
    if (md) return { us: toLocalUs(md.expectedDisplayTime), source: "expectedDisplayTime", unc: periodUs };
    return { us: toLocalUs(now), source: "performance.now", unc: periodUs };
  }

  function ringGrab(v, now, md) {
    if (!v.videoWidth) return;
    ring.grabs += 1;
    if (ring.inFlight >= RING_IN_FLIGHT) { ring.skipped += 1; return; }
    const st = clipStamp(now, md, ringPeriodUs());
    const n = md ? md.presentedFrames : ring.grabs;
    const c = ring.canvas || (ring.canvas = document.createElement("canvas"));
    const w = v.videoWidth; const h = v.videoHeight;   // the stream's size
    if (c.width !== w || c.height !== h) { c.width = w; c.height = h; }
    const t0 = performance.now();
    c.getContext("2d").drawImage(v, 0, 0);
    ring.inFlight += 1;
    const quality = Math.min(1, Math.max(0.01, ((ff.welcome && ff.welcome.jpeg_quality) || 92) / 100));
    c.toBlob((blob) => {   // the canvas is copied at the call: the next grab may draw meanwhile
      ring.inFlight -= 1;
      ring.encodeMs.push(performance.now() - t0);
      if (ring.encodeMs.length > 64) ring.encodeMs.shift();
      if (!blob) { ring.failed += 1; return; }
      const f = { local_us: st.us, source: st.source, unc_us: st.unc, n, blob, w, h };
      ring.frames.push(f);
      ring.bytes += blob.size;
      const k = ring.frames.length;
      if (k > 1 && ring.frames[k - 2].local_us > f.local_us) ring.frames.sort((a, b) => a.local_us - b.local_us);
      ringEvict();
    }, "image/jpeg", quality);
  }

  function ringEvict() {
    const capBytes = (ff.welcome && ff.welcome.max_clip_bytes) || 64 * 1024 * 1024;
    const holdUs = Math.min(Infinity, ...ring.holds.values());   // the earliest window of a clip being cut
    const oldestUs = Math.min(localUs() - ring.spanUs, holdUs);
    const f = ring.frames;
    while (f.length && (ring.bytes > capBytes || f.length > RING_MAX_FRAMES || f[0].local_us < oldestUs)) {
      const old = f.shift();
      ring.bytes -= old.blob.size;
      if (old.local_us >= holdUs) ring.evicted += 1;   // a frame of a window, dropped for memory
    }
  }

  async function captureClip(m, targetUs) {
    const arrivedUs = localUs();
    startRing($("preview"));   // not recording yet: the clip starts at the trigger's arrival
    const beforeUs = Math.round(m.clip_before_s * 1e6);
    const startUs = targetUs - beforeUs;
    const endUs = targetUs + Math.round(m.clip_after_s * 1e6);
    ring.spanUs = Math.max(ring.spanUs, beforeUs + RING_SPAN_US / 2);   // later shots keep a longer ring
    const oldestUs = ring.frames.length ? ring.frames[0].local_us : null;
    const counts = { skipped: ring.skipped, evicted: ring.evicted, grabs: ring.grabs };
    const hold = {};
    ring.holds.set(hold, startUs);
    try {
      for (;;) {   // the after-window, a frame period or two for its last frame, then the encodes in flight
        const leftMs = (endUs + 2 * ringPeriodUs() - localUs()) / 1000;
        if (leftMs <= 0) break;
        await sleep(Math.min(250, Math.max(5, leftMs)));
      }
      const until = performance.now() + 2000;
      while (ring.inFlight && performance.now() < until) await sleep(10);
    } finally {
      ring.holds.delete(hold);
    }
    const inWindow = ring.frames.filter((f) => f.local_us >= startUs && f.local_us <= endUs);
    if (!inWindow.length) throw new Error("no video frame in the clip's window");
    const ref = inWindow.reduce((a, b) => (Math.abs(b.local_us - targetUs) < Math.abs(a.local_us - targetUs) ? b : a));
    const picked = inWindow.filter((f) => f.w === ref.w && f.h === ref.h);   // the size changed (rotation): one size
    const enc = [...ring.encodeMs].sort((a, b) => a - b);
    return { picked, ref, evidence: {
      stamp: hasFrameCallback ? "requestVideoFrameCallback" : "performance.now() at the grab: this browser has no " +
        "requestVideoFrameCallback (a frame may repeat or be missed; its capture was up to a frame period before)",
      window_start_local_us: startUs, window_end_local_us: endUs, trigger_arrived_local_us: arrivedUs,
      ring_started_local_us: ring.startedUs, ring_oldest_at_trigger_local_us: oldestUs,
      frames_in_window: inWindow.length, frames_of_another_size: inWindow.length - picked.length,
      grabs: ring.grabs - counts.grabs, skipped_busy: ring.skipped - counts.skipped,
      evicted_for_memory: ring.evicted - counts.evicted, encode_ms_median: enc.length ? enc[enc.length >> 1] : null,
      frame_period_us: ringPeriodUs(), ring_frames: ring.frames.length, ring_bytes: ring.bytes } };
  }

  async function onClipShoot(m) {
    const targetUs = m.capture_at_us - m.host_from_local_us;
    $("shot").textContent = `${m.shot} (clip, ${m.clip_before_s} s before and ${m.clip_after_s} s after)`;
    $("result").hidden = true;
    activity("armed", "recording the clip", "warn", `shot ${m.shot}: hold still`);
    let r;
    try {
      r = await captureClip(m, targetUs);
    } catch (e) {
      captureFailed("clip", m.shot, e);
      return;
    }
    $("countdown").hidden = true;
    const p = r.picked;
    const blob = new Blob(p.map((f) => f.blob), { type: "application/octet-stream" });
    const photo = $("photo");
    photo.src = URL.createObjectURL(r.ref.blob);
    photo.hidden = false;
    ff.pending[m.shot] = {
      kind: "clip", blob, attempts: 0, inFlight: false,
      begin: { shot: m.shot, image_size_wh: [r.ref.w, r.ref.h], capture_at_us: m.capture_at_us,
        host_from_local_us: m.host_from_local_us, clip_before_s: m.clip_before_s, clip_after_s: m.clip_after_s,
        frame_local_us: p.map((f) => f.local_us), frame_bytes: p.map((f) => f.blob.size),
        stamp_source: p.map((f) => f.source), stamp_uncertainty_us: p.map((f) => f.unc_us),
        presented_frames: p.map((f) => f.n),
        evidence: { ...r.evidence, jpeg_quality: (ff.welcome && ff.welcome.jpeg_quality) || 92,
          requested_jpeg_quality: m.jpeg_quality, wall_minus_perf_us: wallMinusPerfUs(), page_version: ff.version,
          cross_origin_isolated: !!window.crossOriginIsolated } },
    };
    activity("captured", "clip recorded", "ok", `shot ${m.shot}: ${p.length} frames ${r.ref.w}\u00d7${r.ref.h}, ` +
      `${(blob.size / 2 ** 20).toFixed(1)} MiB`);
    beginUpload(m.shot);
  }

  // -- upload ----------------------------------------------------------------------------
  function beginUpload(shot) {
    const p = ff.pending[shot];
    if (!p || !ws || ws.readyState !== WebSocket.OPEN || !ff.sync || ff.uploading) return;
    p.attempts += 1;
    p.inFlight = true;
    ff.uploading = { shot, sent: 0 };
    send({ type: p.kind === "clip" ? "web_clip_begin" : "web_upload_begin", ...p.begin, size_bytes: p.blob.size,
      attempt: p.attempts });
    ff.uploadTimes[shot] = { begin_ms: performance.now() };
    activity("uploading", "uploading\u2026", "busy", `shot ${shot}: ${(p.blob.size / 1024).toFixed(0)} KiB` +
      (p.attempts > 1 ? ` (attempt ${p.attempts})` : ""));
  }

  function sendChunks(shot) {
    const p = ff.pending[shot];
    const sock = ws;
    if (!p || !sock) return;
    if (ff.debug.closeMidUpload) {   // test hook: the connection drops mid-upload
      ff.debug.closeMidUpload = false;
      sock.send(p.blob.slice(0, Math.floor(p.blob.size / 2)));
      event("test: closing the connection mid-upload", "warn");
      sock.close();
      return;
    }
    const chunk = ff.welcome.chunk_bytes;
    for (let off = 0; off < p.blob.size; off += chunk) {
      sock.send(p.blob.slice(off, off + chunk));
      ff.uploading.sent = Math.min(off + chunk, p.blob.size);
    }
  }

  function onUploadState(m) {
    const p = ff.pending[m.shot];
    if (m.state === "go") { sendChunks(m.shot); return; }
    if (ff.uploadTimes[m.shot]) ff.uploadTimes[m.shot][`${m.state}_ms`] = performance.now();
    if (m.state === "received") {
      activity("received", "uploaded to the gateway", "busy", `shot ${m.shot}: on its way to the host`);
      return;
    }
    if (ff.uploading && ff.uploading.shot === m.shot) ff.uploading = null;
    if (m.state === "stored") {
      delete ff.pending[m.shot];
      ff.uploads += 1;
      showMessage("");
      activity("uploaded", "uploaded \u2714", "ok", `shot ${m.shot}: stored at the host`);
    } else if (m.state === "refused") {
      delete ff.pending[m.shot];
      showMessage(`Photo of shot ${m.shot} refused: ${m.message}`);
      activity("refused", "photo refused", "err", m.message);
    }
    if (p && !ff.uploading) {
      const next = Object.keys(ff.pending).find((s) => !ff.pending[s].inFlight);
      if (next) beginUpload(next);
    }
  }

  function onResult(m) {
    ff.results.push(m);
    const v = $("resultvideo");
    v.src = m.video_url;
    $("result").hidden = false;
    event(`bullet-time video of shot ${m.shot} is ready`, "ok");
    v.play().catch(() => {});
  }

  // -- the console's requests: thumbnails while it is open, the exposure lock ------------------
  let previewTimer = null;
  let previewUntil = 0;
  function onPreviewRequest(m) {
    previewUntil = performance.now() + m.lease_ms;
    clearInterval(previewTimer);
    previewTimer = m.lease_ms ? setInterval(() => sendPreview(m.max_width_px), m.interval_ms) : null;
  }

  async function sendPreview(width) {
    if (performance.now() > previewUntil) { clearInterval(previewTimer); previewTimer = null; return; }
    const v = $("preview");
    if (!v.videoWidth || ff.uploading) return;
    const c = document.createElement("canvas");
    c.width = Math.min(width, v.videoWidth);
    c.height = Math.max(1, Math.round(v.videoHeight * c.width / v.videoWidth));
    c.getContext("2d").drawImage(v, 0, 0, c.width, c.height);
    const blob = await new Promise((res) => c.toBlob(res, "image/jpeg", 0.6));
    // a photo upload owns the binary messages: no thumbnail then
    if (!blob || ff.uploading || !ws || ws.readyState !== WebSocket.OPEN) return;
    send({ type: "web_preview_begin", size_bytes: blob.size, image_size_wh: [c.width, c.height] });
    ws.send(blob);
    ff.previews += 1;
  }

  // field -> [the capability, its manual mode (constraint, value), unit factor from ours to the browser's]
  const SETTINGS = {
    exposure_us: ["exposureTime", ["exposureMode", "manual"], 0.01],   // exposureTime is in 100 us
    iso: ["iso", ["exposureMode", "manual"], 1],
    wb_kelvin: ["colorTemperature", ["whiteBalanceMode", "manual"], 1],
  };

  function currentSettings(track) {
    const s = track && track.getSettings ? track.getSettings() : {};
    const out = {};
    for (const [f, [cap, , k]] of Object.entries(SETTINGS)) if (s[cap] > 0) out[f] = s[cap] / k;
    return out;
  }

  async function onCameraSettings(m) {
    const track = ff.stream && ff.stream.getVideoTracks()[0];
    const caps = track && track.getCapabilities ? track.getCapabilities() : {};
    const applied = {};
    const unsupported = {};
    if (m.mode === "lock") {
      for (const [f, [cap, [modeName, modeValue], k]] of Object.entries(SETTINGS)) {
        if (!(m[f] > 0)) continue;
        if (!track) { unsupported[f] = "the page has no camera"; continue; }
        const modes = caps[modeName] || [];
        if (!(cap in caps) || !modes.includes(modeValue)) {
          unsupported[f] = `this browser offers no manual ${cap} for this camera`;
          continue;
        }
        try {
          await track.applyConstraints({ advanced: [{ [modeName]: modeValue, [cap]: m[f] * k }] });
          applied[f] = m[f];
        } catch (e) {
          unsupported[f] = `${e.name}: ${e.message}`;
        }
      }
      Object.assign(ff.lock, applied);
    } else if (m.mode === "unlock") {
      if (track && (caps.exposureMode || caps.whiteBalanceMode)) {
        const back = {};
        if ((caps.exposureMode || []).includes("continuous")) back.exposureMode = "continuous";
        if ((caps.whiteBalanceMode || []).includes("continuous")) back.whiteBalanceMode = "continuous";
        await track.applyConstraints({ advanced: [back] }).catch(() => {});
      }
      ff.lock = {};
    }
    const reply = { request_id: m.request_id, mode: m.mode, locked: Object.keys(ff.lock).length > 0, applied,
      unsupported, current: currentSettings(track) };
    ff.settingsReplies.push(reply);
    send({ type: "web_settings_reply", ...reply });
    if (m.mode === "lock") {
      const no = Object.keys(unsupported);
      event(no.length ? `exposure lock: this camera cannot apply ${no.join(", ")}` : "exposure and white balance locked",
        no.length ? "warn" : "ok");
    }
  }

  // -- lifecycle -------------------------------------------------------------------------
  $("retry").addEventListener("click", () => startCamera());
  document.addEventListener("visibilitychange", () => {
    if (document.visibilityState !== "visible") return;
    event("visible again: checking the camera and the connection");
    const v = $("preview");
    if (v.srcObject && v.paused) v.play().catch(() => {});
    if (!ws) { backoffMs = 500; connect(); } else if (ff.welcome) startCamera();
  });
  window.addEventListener("online", () => { if (!ws) { backoffMs = 500; connect(); } });
  ff.reconnect = () => { if (ws) ws.close(); else connect(); };

  refresh();
  connect();
})();
