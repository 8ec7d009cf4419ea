// freezeframe operator console: the rig's cameras, the exposure lock, the shoot button, the gallery
// (docs/web.md). Messages: protocol/messages.py, section "the operator console". No code from anywhere else.
"use strict";

(() => {
  const PAGE_VERSION = 1;      // protocol/messages.py CONSOLE_PROTOCOL_VERSION
  const SCHEMA_VERSION = 1;    // protocol/constants.py SCHEMA_VERSION
  const COUNTDOWN_S = 3;
  const VIDEO_FILES = [         // pipeline/shotdir.py VIDEO_FILES
    ["bullet_time.mp4", "mp4"], ["bullet_time.gif", "GIF"], ["bullet_time.webp", "WebP"],
    ["bullet_time_boomerang.mp4", "boomerang mp4"], ["bullet_time_boomerang.gif", "boomerang GIF"],
    ["bullet_time_boomerang.webp", "boomerang WebP"]];
  const $ = (id) => document.getElementById(id);
  const el = (tag, props = {}, ...kids) => {
    const e = Object.assign(document.createElement(tag), props);
    for (const k of kids) e.append(k);
    return e;
  };
  const fmt = (v, digits = 3) => (v === null || v === undefined ? "\u2013" : Number(v).toFixed(digits));

  const ffc = window.ffc = {
    welcome: null, authed: false, token: sessionStorage.getItem("ffc.token") || "", state: null,
    notices: [], gallery: [], shootsSent: 0, galleryShown: "",
  };
  let ws = null;

  function send(obj) {
    if (!ws || ws.readyState !== WebSocket.OPEN) return false;
    ws.send(JSON.stringify({ v: SCHEMA_VERSION, ...obj }));
    return true;
  }

  const withToken = (path) => `${path}${path.includes("?") ? "&" : "?"}t=${encodeURIComponent(ffc.token)}`;

  function notice(level, text) {
    ffc.notices.push({ level, text });
    const n = $("notice");
    n.hidden = false;
    n.className = `notice ${level}`;
    n.textContent = text;
  }

  function connect() {
    ws = new WebSocket(`wss://${location.host}/console/ws`);
    ws.onopen = () => send({ type: "console_hello", page_version: PAGE_VERSION, token: ffc.token });
    ws.onmessage = (ev) => onMessage(JSON.parse(ev.data));
    ws.onclose = () => {
      ws = null;
      $("rigstate").className = "pill err";
      $("rigstate").textContent = "gateway gone: reconnecting";
      setTimeout(connect, 1000);
    };
  }

  function onMessage(m) {
    switch (m.type) {
      case "console_welcome": onWelcome(m); break;
      case "console_state": onState(m); break;
      case "console_gallery_list": onGallery(m); break;
      case "console_notice": notice(m.level, m.message); onNotice(m); break;
      default: break;
    }
  }

  function onWelcome(m) {
    ffc.welcome = m;
    ffc.authed = m.authed;
    $("rig").textContent = `rig ${m.rig}`;
    if (m.token) { ffc.token = m.token; sessionStorage.setItem("ffc.token", m.token); }
    $("login").hidden = m.authed || !m.auth_needed;
    for (const id of ["controls", "camerasection", "shotsection", "gallerysection"]) $(id).hidden = !m.authed;
    if (!m.authed && m.auth_needed && ffc.triedLogin) {
      $("loginerror").hidden = false;
      $("loginerror").textContent = m.message;
      notice("error", m.message);
    } else if (!m.authed && m.message && !m.auth_needed) {
      notice("error", m.message);
    }
    if (m.authed) {
      if (ffc.triedLogin) $("notice").hidden = true;   // the login's errors are over
      send({ type: "console_gallery", limit: 20 });
    }
  }

  function onNotice(m) {
    if (/re-render .*done/.test(m.message)) send({ type: "console_gallery", limit: 20 });
  }

  // -- cameras ------------------------------------------------------------------------------
  const tiles = {};
  function tileFor(cam) {
    if (tiles[cam]) return tiles[cam];
    const img = el("img", { alt: `${cam} thumbnail` });
    const thumb = el("div", { className: "thumb" }, img, el("div", { className: "vline" }), el("div", { className: "hline" }));
    const state = el("span", { className: "state" });
    const dl = el("dl");
    const root = el("div", { className: "tile" }, thumb, el("div", { className: "name" }, el("span", { textContent: cam }), state), dl);
    root.dataset.cam = cam;
    $("tiles").append(root);
    tiles[cam] = { root, img, state, dl, previews: -1 };
    const opt = el("option", { value: cam, textContent: cam });
    $("reference").append(opt);
    return tiles[cam];
  }

  function settingsText(s) {
    if (!s) return ["\u2013", ""];
    const applied = Object.keys(s.applied || {});
    const no = Object.entries(s.unsupported || {});
    const head = s.locked ? `locked (${applied.join(", ") || "kept"})` : (s.mode === "unlock" ? "auto (unlocked)" : "auto");
    const cur = s.current || {};
    const values = cur.exposure_us ? ` ${fmt(cur.exposure_us / 1000, 2)} ms ISO ${fmt(cur.iso, 0)} ${fmt(cur.wb_kelvin, 0)} K` : "";
    return [head + values, no.length ? `cannot: ${no.map(([f, why]) => `${f} (${why})`).join("; ")}` : ""];
  }

  function renderTile(t) {
    const v = tileFor(t.cam);
    v.root.className = `tile ${t.state}`;
    v.state.textContent = t.state;
    if (t.previews !== v.previews && t.previews > 0) {
      v.previews = t.previews;
      v.img.src = withToken(`/console/thumb/${t.cam}.jpg?n=${t.previews}`);
    }
    const [set, cannot] = settingsText(t.settings);
    const rows = [
      ["sweep", `${t.place} of ${t.of}`],
      ["offset", t.offset_ms === null ? "syncing" : `${fmt(t.offset_ms)} \u00b1 ${fmt(t.uncertainty_ms)} ms`],
      ["delay", t.delay_ms === null ? "\u2013" : `${fmt(t.delay_ms)} ms`],
      ["last seen", `${fmt(t.last_seen_s, 1)} s ago`],
      ["kind", t.browser ? "browser" : "node"],
      ["exposure", set],
    ];
    v.dl.replaceChildren(...rows.flatMap(([k, x]) => [el("dt", { textContent: k }), el("dd", { textContent: x })]));
    if (cannot) v.dl.append(el("dt", { textContent: "" }), el("dd", { className: "unsupported", textContent: cannot }));
  }

  // -- the shot -------------------------------------------------------------------------------
  function stage(name, text) {
    return el("div", { className: "stage" }, el("b", { textContent: name }), el("span", { textContent: text }));
  }

  function renderShot(s) {
    $("shotid").textContent = s.shot || (s.state === "idle" ? "none yet" : s.state);
    const n = (p) => (p[1] ? `${p[0]}/${p[1]}` : "\u2013");
    $("stages").replaceChildren(stage("state", s.state), stage("frames stored", n(s.frames)),
      stage("geometry", s.geometry || "\u2013"), stage("textures", n(s.textures)), stage("rendering frame", n(s.rendering)));
    $("shotmessage").textContent = s.message + (s.errors.length ? ` \u2014 ${s.errors[s.errors.length - 1]}` : "");
    $("missing").hidden = !s.missing.length;
    $("missing").textContent = `missing cameras: ${s.missing.join(", ")}`;
    const video = $("resultvideo");
    if (s.video_url && video.dataset.shot !== s.shot) {
      video.dataset.shot = s.shot;
      video.src = withToken(s.video_url);
      video.hidden = false;
      video.play().catch(() => {});
      send({ type: "console_gallery", limit: 20 });
    }
  }

  function onState(m) {
    ffc.state = m;
    $("rigstate").className = `pill ${m.rig_up ? "ok" : "busy"}`;
    $("rigstate").textContent = m.rig_up ? "rig up" : "waiting for the rig";
    $("camcount").textContent = `${m.cameras.length} (${m.message})`;
    for (const t of m.cameras) renderTile(t);
    for (const cam of Object.keys(tiles)) if (!m.cameras.some((t) => t.cam === cam)) tiles[cam].root.remove();
    renderShot(m.shot);
  }

  // -- gallery --------------------------------------------------------------------------------
  function renderForm(shot) {
    const f = el("form");
    const num = (name, value, step) => el("input", { type: "number", name, value, step, min: step });
    const easing = el("select", { name: "easing" }, ...["none", "smoothstep", "sine"].map((e) => el("option", { value: e, textContent: e })));
    const box = (name, checked) => el("label", {}, el("input", { type: "checkbox", name, checked }), ` ${name}`);
    f.append("duration", num("duration_s", 4, 0.5), "s  speed", num("speed", 1, 0.25), "easing", easing,
      box("gif", true), box("webp", true), box("boomerang", false), el("button", { type: "submit", textContent: "re-render" }));
    f.addEventListener("submit", (ev) => {
      ev.preventDefault();
      const d = new FormData(f);
      send({ type: "console_render", shot, duration_s: Number(d.get("duration_s")), speed: Number(d.get("speed")),
        easing: d.get("easing"), gif: d.has("gif"), webp: d.has("webp"), boomerang: d.has("boomerang") });
    });
    return f;
  }

  // A clip shot's scrubber (docs/clips.md): one camera's stored clip frames over the window, and a
  // button that queues a render frozen at the chosen instant (cmd/render-request with at_s).
  function clipScrubber(s, file) {
    const cams = s.files.filter((f) => /^clips\/[^/]+\.json$/.test(f)).map((f) => f.slice(6, -5));
    if (!cams.length) return null;
    const pick = el("select", {}, ...cams.map((c) => el("option", { value: c, textContent: c })));
    const range = el("input", { type: "range", min: -1, max: 1, step: 0.001, value: 0 });
    const label = el("span", { textContent: "+0.000 s" });
    const img = el("img", { className: "clipframe", alt: "clip frame" });
    const button = el("button", { type: "button", textContent: "render at this instant" });
    let clip = null;
    const show = () => {
      const t = Number(range.value);
      label.textContent = `${t >= 0 ? "+" : ""}${t.toFixed(3)} s`;
      if (!clip) return;
      // Times relative to the trigger: the ns values (about 1.8e18) are beyond a double's integers.
      const rel = (f) => (f.frame_host_ns - clip.capture_at_ns) / 1e9;
      let best = 0;
      clip.frames.forEach((f, i) => { if (Math.abs(rel(f) - t) < Math.abs(rel(clip.frames[best]) - t)) best = i; });
      img.src = file(`clips/${pick.value}/${String(best).padStart(4, "0")}.jpg`);
      img.title = `frame ${best}: ${rel(clip.frames[best]).toFixed(3)} s from the trigger`;
    };
    const load = async () => {
      clip = await (await fetch(file(`clips/${pick.value}.json`))).json();
      range.min = (clip.window_start_ns - clip.capture_at_ns) / 1e9;
      range.max = (clip.window_end_ns - clip.capture_at_ns) / 1e9;
      show();
    };
    range.addEventListener("input", show);
    pick.addEventListener("change", load);
    button.addEventListener("click", () => send({ type: "console_render", shot: s.shot, at_s: Number(range.value),
      duration_s: 4, speed: 1, easing: "none", gif: false, webp: false, boomerang: false }));
    load();
    return el("div", { className: "scrubber" }, el("div", {}, "clip ", pick, " ", range, " ", label, " ", button), img);
  }

  function onGallery(m) {
    ffc.gallery = m.shots;
    const items = m.shots.map((s) => {
      const file = (rel) => withToken(`/console/files/${s.shot}/${rel}`);
      const links = el("div", { className: "links" });
      const groups = [["", VIDEO_FILES], ...s.renders.map((r) => [`renders/${r}/`, VIDEO_FILES])];
      for (const [prefix, names] of groups) {
        for (const [name, label] of names) {
          const rel = prefix + name;
          if (s.files.includes(rel)) {
            links.append(el("a", { href: `${file(rel)}&download=1`, textContent: prefix ? `${prefix}${label}` : label,
              className: "download", download: `${s.shot}-${rel.replaceAll("/", "-")}` }));
          }
        }
      }
      for (const rel of s.files.filter((f) => /^bullet_time@[^/]+\.mp4$/.test(f))) {
        links.append(el("a", { href: `${file(rel)}&download=1`, textContent: rel.slice(11, -4) + " (frozen there)",
          className: "download", download: `${s.shot}-${rel}` }));
      }
      links.append(el("a", { href: withToken(`/console/zip/${s.shot}.zip`), textContent: "shot folder (zip)", className: "download" }));
      const media = s.files.includes("bullet_time.mp4")
        ? el("video", { src: file("bullet_time.mp4"), controls: true, muted: true, loop: true, playsInline: true, preload: "metadata" })
        : el("div", { className: "dim", textContent: `no video (${s.status})` });
      const st = s.report.stages_s || {};
      const stages = Object.entries(st).filter(([, v]) => v > 0).map(([k, v]) => `${k} ${fmt(v, 2)} s`).join(", ");
      const spread = s.report.sync_spread_ms;
      const info = el("div", {},
        el("div", {}, el("b", { textContent: s.shot }), ` \u2014 ${s.status}, ${s.delivered.length} cameras` +
          (s.missing.length ? `, missing ${s.missing.join(", ")}` : "")),
        el("div", { className: "dim", textContent: `sync spread ${spread === null ? "\u2013" : fmt(spread) + " ms"}; ` +
          `total ${fmt(s.report.total_s, 2)} s; ${stages || "no stage figures yet"}` }),
        links, renderForm(s.shot), ...[clipScrubber(s, file)].filter(Boolean));
      const row = el("div", { className: "shot" }, media, info);
      row.dataset.shot = s.shot;
      return row;
    });
    $("gallery").replaceChildren(...(items.length ? items : [el("div", { className: "dim", textContent: "no shots yet" })]));
  }

  // -- buttons --------------------------------------------------------------------------------
  $("loginform").addEventListener("submit", (ev) => {
    ev.preventDefault();
    ffc.triedLogin = true;
    $("loginerror").hidden = true;
    send({ type: "console_login", password: $("password").value });
  });
  $("lock").addEventListener("click", () => send({ type: "console_lock", mode: "lock", reference: $("reference").value }));
  $("unlock").addEventListener("click", () => send({ type: "console_lock", mode: "unlock", reference: "" }));
  $("refresh").addEventListener("click", () => send({ type: "console_gallery", limit: 20 }));
  $("shoot").addEventListener("click", () => {
    const running = ffc.state && ["requested", "capturing", "processing"].includes(ffc.state.shot.state);
    if (running) { send({ type: "console_shoot", countdown_s: 0 }); return; }   // the gateway says why not
    const c = $("countdown");
    let left = COUNTDOWN_S;
    $("shoot").disabled = true;
    c.hidden = false;
    c.textContent = String(left);
    const timer = setInterval(() => {
      left -= 1;
      if (left > 0) { c.textContent = String(left); return; }
      clearInterval(timer);
      c.textContent = "now";
      setTimeout(() => { c.hidden = true; }, 800);
      $("shoot").disabled = false;
      ffc.shootsSent += 1;
      send({ type: "console_shoot", countdown_s: COUNTDOWN_S });
    }, 1000);
  });

  connect();
})();
