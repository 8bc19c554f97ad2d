// voxlight viewer: plain JS, no build step.
//
// One WebSocket per volume (/volumes/{id}/ws).  While the user drags, the page sends
// "interactive" requests for small JPEG frames, one in flight at a time (the newest state goes
// out as soon as the previous frame arrives, so frames never pile up); on release it sends a
// "still" request for a full-size PNG, and the server keeps pushing refined frames until
// converged.  Every frame comes with a status saying what it is (its parameters, transfer
// function and refinement), and the page labels the frame on screen by that, never by what was
// asked for last.  The address bar always holds the current view (so a link reopens it).
//
// Signing in: with an API key, the key is given once to POST /session, which sets an HttpOnly
// cookie; the page never keeps the key and never puts it in a URL (the WebSocket and every
// request carry the cookie).
"use strict";

(() => {
  const $ = (id) => document.getElementById(id);
  const enc = encodeURIComponent;
  const params = new URL(location.href).searchParams;

  // --- messages: the connection has its own badge; the message line keeps what matters -------
  // kinds: "task" (something under way), "done" (its result), "error"; an "info" (a passing
  // remark) never replaces a result or an error, everything else replaces what is there.
  let lasting = false;
  function note(text, kind = "info") {
    if (kind === "info" && lasting) return;
    $("message").textContent = text;
    $("message").dataset.kind = kind;
    lasting = kind === "done" || kind === "error";
  }
  function setConn(state, text) {
    $("conn").dataset.state = state;
    $("conn").textContent = text;
  }

  // --- signing in and the API ------------------------------------------------------------------
  let signingIn = null;
  function signIn() {
    if (signingIn) return signingIn;
    signingIn = new Promise((resolve) => {
      const dlg = $("login");
      $("login-error").textContent = "";
      $("login-form").onsubmit = async (e) => {
        e.preventDefault();
        const resp = await fetch("session", { method: "POST", headers: { "Content-Type": "application/json" },
                                              body: JSON.stringify({ api_key: $("login-key").value }) });
        if (!resp.ok) { $("login-error").textContent = "That is not this service's key."; return; }
        $("login-key").value = "";
        dlg.close();
        $("sign-out").hidden = false;
        resolve();
      };
      dlg.showModal();
      $("login-key").focus();
    }).finally(() => { signingIn = null; });
    return signingIn;
  }
  $("sign-out").addEventListener("click", async () => {
    await fetch("session", { method: "DELETE" });
    location.reload();
  });

  // A PACS credential for passthrough DICOMweb sources: typed into the PACS panel, or handed over by a
  // launching viewer in the fragment (#pacs_auth=..., never sent to a server); kept for this tab only.
  let pacsAuth = sessionStorage.getItem("voxlight_pacs_auth") || "";
  const fragment = new URLSearchParams(location.hash.slice(1));
  if (fragment.get("pacs_auth")) {
    pacsAuth = fragment.get("pacs_auth");
    sessionStorage.setItem("voxlight_pacs_auth", pacsAuth);
    history.replaceState(null, "", location.pathname + location.search);
  }

  async function api(path, opts = {}) {
    for (let attempt = 0; ; attempt++) {
      const headers = { ...(pacsAuth ? { "X-PACS-Authorization": pacsAuth } : {}), ...(opts.headers || {}) };
      const resp = await fetch(path, { ...opts, headers });
      // a PACS refusing passthrough credentials (realm "pacs") is not voxlight's key
      const pacs401 = (resp.headers.get("WWW-Authenticate") || "").includes('realm="pacs"');
      if (resp.status === 401 && !pacs401 && attempt < 3) { await signIn(); continue; }
      if (!resp.ok) {
        let detail = resp.statusText;
        try { detail = (await resp.json()).detail || detail; } catch (_) { /* not JSON */ }
        throw new Error(`${resp.status}: ${detail}`);
      }
      return resp;
    }
  }

  // --- the view: everything a frame depends on, read from and written to the address bar ----------
  const num = (name, dflt) => (params.has(name) && Number.isFinite(+params.get(name)) ? +params.get(name) : dflt);
  const triple = (name, dflt) => {
    const v = (params.get(name) || "").split(",").map(Number);
    return v.length === 3 && v.every(Number.isFinite) ? v : dflt;
  };
  const pair = (name) => {
    const v = (params.get(name) || "").split(",").map(Number);
    return v.length === 2 && v.every(Number.isFinite) && v[1] > 0 ? v : null;
  };
  const json = (name) => { try { return JSON.parse(params.get(name)); } catch (_) { return null; } };
  // The viewer opens on the view that shows the illumination best: scattering (global light with
  // first-order in-scattering; the demo head in CT-Bone: docs/viewer.png).
  // The camera and light a view opens with are the service's defaults (one set for the viewer, the
  // API and the CLI: voxlight/camera.py DEFAULT_VIEW, DEFAULT_LIGHT), read from its API description
  // before the first frame (loadShading); Reset view returns to them.
  const HOME = { azimuth: 0, elevation: 0, zoom: 1, pan_x: 0, pan_y: 0 };
  const LIGHT_HOME = { light_azimuth: 0, light_elevation: 0 };
  const CAMERA = Object.keys(HOME);
  const view = {
    volume: params.get("volume") || "demo",
    mode: params.get("mode") || "scattering",    // the viewer's first mode; GET /modes lists them
    preset: params.get("preset") || "",          // "": the volume's default for its modality
    tf: json("tf"),                              // an edited transfer function (its window applied), or null
    emission: params.get("emission") === "1",
    crop_light: params.get("crop_light") !== "0",   // the crop box cuts the illumination too: cut faces lit
    ...Object.fromEntries(CAMERA.map((k) => [k, num(k, HOME[k])])),
    light_azimuth: num("light_azimuth", LIGHT_HOME.light_azimuth),
    light_elevation: num("light_elevation", LIGHT_HOME.light_elevation),
    tf_shift: num("tf_shift", 0), tf_scale: num("tf_scale", 1),
    clip_min: triple("clip_min", [0, 0, 0]), clip_max: triple("clip_max", [1, 1, 1]),
    shading: {},                                 // shading / quality values the user set (name -> value)
    layout: params.get("layout") === "2x2" ? "2x2" : "1x1",   // one view, or the planes and the 3D view
    show: ["axial", "coronal", "sagittal"].includes(params.get("show")) ? params.get("show") : "3d",  // the one view
    point: triple("point", [0, 0, 0]),           // the crosshair: mm, LPS, the volume box's centre at 0
    slice_window: pair("slice_window"),          // the slices' [level, width]; null: the service's default
    slab: (() => {                               // the slices' slab: [thickness mm, how combined]; 0: thin
      const [mm, how] = (params.get("slab") || "").split(",");
      return Number.isFinite(+mm) && +mm > 0 ? [Math.min(+mm, 500), how || "mip"] : [0, how || "mip"];
    })(),
  };

  // The Segmentations panel (static/segmentations.js): its labels' colours, visibility and opacity
  // go into every frame; a change is a new still.
  const segs = window.VoxlightSegmentations($("seg-panel"), {
    api, note, changed: () => { still(); loadSlices(); },
    initial: Object.fromEntries(["segmentation", "labels", "show_volume"].map((k) => [k, params.get(k)])),
  });

  // --- layout and frame size -----------------------------------------------------------------------
  // A cell is as large as the window allows (?size=N fixes it, and the frame's edge with it); the 3D
  // frame is rendered at the cell's size times the screen's pixel ratio, up to the service's largest
  // image (VOXLIGHT_MAX_IMAGE_SIZE, from its API description), so it is sharp on a 2x screen.  A
  // phone shows one view, with the switcher.
  const phone = () => matchMedia("(max-width: 640px)").matches;
  const layout = () => (phone() ? "1x1" : view.layout);
  let maxImage = 2048, CELL = 512;   // a view's inner edge (the frame's, in CSS pixels), inside its border
  const BORDERS = 2;   // a view's border, both sides (viewer.css #stage, .slice): the frame is its inner box
  function cellEdge() {
    if (params.has("size")) return Math.max(16, Math.round(num("size", 512)));
    const cols = layout() === "2x2" ? 2 : 1;
    const page = document.documentElement.clientWidth;
    const w = page - 24 - (page > 900 ? 410 : 0);   // the controls beside the view on a wide page
    const h = innerHeight - document.querySelector("header").offsetHeight - 150;    // the view bar, progress and labels below
    const edge = phone() ? w : Math.min(w, h);
    return Math.max(120, Math.floor((edge - (cols - 1) * 4) / cols) - BORDERS);
  }
  const frameEdge = () => Math.min(maxImage, params.has("size") ? CELL : Math.round(CELL * (devicePixelRatio || 1)));

  function viewQuery() {
    const q = new URLSearchParams();
    if (view.volume === launched) {   // a launched series is found again by its source and UIDs
      for (const k of ["source", "study", "series"]) q.set(k, params.get(k));
    }
    q.set("volume", view.volume);
    q.set("mode", view.mode);
    if (view.tf) q.set("tf", JSON.stringify(view.tf));
    else if (view.preset) q.set("preset", view.preset);
    if (view.emission) q.set("emission", "1");
    if (!view.crop_light) q.set("crop_light", "0");
    for (const k of CAMERA) if (view[k] !== HOME[k]) q.set(k, +view[k].toFixed(4));
    q.set("light_azimuth", +view.light_azimuth.toFixed(2));
    q.set("light_elevation", +view.light_elevation.toFixed(2));
    if (view.tf_shift !== 0) q.set("tf_shift", +view.tf_shift.toFixed(3));
    if (view.tf_scale !== 1) q.set("tf_scale", +view.tf_scale.toFixed(5));
    if (view.clip_min.some((c) => c !== 0)) q.set("clip_min", view.clip_min.join(","));
    if (view.clip_max.some((c) => c !== 1)) q.set("clip_max", view.clip_max.join(","));
    for (const [k, v] of Object.entries(view.shading)) q.set(k, v);
    if (params.has("size")) q.set("size", CELL);
    if (view.layout !== "1x1") q.set("layout", view.layout);
    if (view.show !== "3d") q.set("show", view.show);
    if (view.point.some((c) => c !== 0)) q.set("point", view.point.map((c) => +c.toFixed(2)).join(","));
    if (view.slice_window) q.set("slice_window", view.slice_window.map((c) => +c.toFixed(1)).join(","));
    if (view.slab[0] > 0) q.set("slab", view.slab.join(","));
    segs.link(q);
    return q;
  }
  const viewLink = () => `${location.origin}${location.pathname}?${viewQuery()}`;

  // --- frames over the socket --------------------------------------------------------------------
  let dragScale = 0.4;          // fraction of the frame's edge used while dragging (adapted to the frame time)
  let ws = null, inFlight = false, pendingInteractive = false, wantStill = false, refineDrag = false;
  let meta = null;              // the JSON status preceding the next binary frame
  let frameCount = 0, lastUrl = null, seq = 0, stillSeq = 0, shown = null;
  // the terms (GET /modes) that read the light's direction: Blinn-Phong's gradient, the shadow volume's
  const LIGHT_TERMS = ["gradient", "shadow", "scatter"];
  let modeLabels = {}, modeLit = {}, base = null;   // base: the window of the TF before tf_shift/tf_scale (from a frame)

  const stage = $("stage"), img = $("frame");
  let volumeName = "";          // the name of the volume whose socket is open (the frame label says it)

  function message(interactive) {
    const edge = frameEdge();
    const w = interactive ? Math.max(64, Math.round(edge * dragScale)) : edge;
    const spv = view.shading.samples_per_voxel ?? 1;
    const m = {
      mode: view.mode, width: w, height: w, emission: view.emission, crop_illumination: view.crop_light,
      ...Object.fromEntries(CAMERA.map((k) => [k, view[k]])),
      light_azimuth: view.light_azimuth, light_elevation: view.light_elevation,
      tf_shift: view.tf_shift, tf_scale: view.tf_scale, clip_min: view.clip_min, clip_max: view.clip_max,
      ...view.shading,
      format: interactive ? "jpeg" : "png", quality: interactive ? 70 : 90,
      samples_per_voxel: interactive ? Math.max(0.25, spv / 2) : spv,   // drag frames: half the samples
      // orbiting and cropping reuse the cached illumination (no step); a new light or TF needs one
      steps: interactive && !refineDrag ? 0 : 1,
      interactive, seq: ++seq,
    };
    if (view.tf) m.tf = view.tf;
    else if (view.preset) m.preset = view.preset;
    Object.assign(m, segs.fields());   // the segmentation drawn, if any
    return m;
  }

  function connect() {
    if (ws) { ws.onclose = ws.onmessage = null; ws.close(); }
    inFlight = false; meta = null;
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    // voxlight's own key: the session cookie; a passthrough PACS credential cannot be a header here
    const q = pacsAuth ? "?" + new URLSearchParams({ pacs_auth: pacsAuth }) : "";
    const sock = new WebSocket(`${proto}//${location.host}/volumes/${enc(view.volume)}/ws${q}`);
    sock.binaryType = "blob";
    ws = sock;
    setConn("connecting", "connecting…");
    sock.onopen = () => { setConn("connected", "connected"); still(); };
    sock.onclose = (ev) => {
      if (sock !== ws) return;
      if (ev.code === 1008 && /key/i.test(ev.reason)) {
        setConn("closed", "signed out");
        signIn().then(connect);
      } else if (ev.code === 1008) {
        setConn("closed", "closed");
        note(ev.reason || "the service closed the connection", "error");
      } else {
        setConn("closed", "reconnecting…");
        setTimeout(() => { if (sock === ws) connect(); }, 1000);
      }
    };
    sock.onmessage = (ev) => {
      if (sock !== ws) return;   // a late frame of the previous volume
      if (typeof ev.data === "string") {
        const msg = JSON.parse(ev.data);
        if (msg.type === "frame") meta = msg;
        else if (msg.type === "busy") $("busy").hidden = false;
        else if (msg.type === "waiting") $("progress-text").textContent = msg.detail;
        else if (msg.type === "error") { note(msg.detail, "error"); inFlight = false; pump(); }
        return;
      }
      const m = meta || {};
      meta = null;
      if (m.seq !== undefined && m.seq !== null && m.seq !== seq) return;  // answer to an older request
      showFrame(ev.data, m);
    };
  }

  function send(m) {
    if (!ws || ws.readyState !== WebSocket.OPEN) return false;
    ws.send(JSON.stringify(m));
    inFlight = true;
    return true;
  }
  function interactive(refine = false) { refineDrag = refine; pendingInteractive = true; wantStill = false; pump(); }
  function still() { pendingInteractive = false; refineDrag = false; wantStill = true; pump(); }
  function pump() {
    if (inFlight) return;
    if (pendingInteractive) { pendingInteractive = false; send(message(true)); }
    else if (wantStill) {
      wantStill = false;
      history.replaceState(null, "", "?" + viewQuery());   // the address bar holds the view
      if (send(message(false))) { stillSeq = seq; $("pending").hidden = shown === null; }
    }
  }
  let settleTimer = null;
  function settle(refine = false) {   // wheel and keys: drag frames now, a still once they stop
    interactive(refine);
    clearTimeout(settleTimer);
    settleTimer = setTimeout(still, 250);
  }

  function showFrame(blob, m) {
    const u = URL.createObjectURL(blob);
    img.onload = () => { if (lastUrl) URL.revokeObjectURL(lastUrl); lastUrl = u; };
    img.src = u;
    frameCount++;
    shown = { blob, m };
    $("busy").hidden = true;
    if (m.interactive) {
      // keep drag frames under ~70 ms: adapt their resolution
      const t = (m.timings && m.timings.total) || 0;
      if (t > 70) dragScale = Math.max(0.15, dragScale * 0.85);
      else if (t < 30) dragScale = Math.min(0.75, dragScale * 1.1);
      inFlight = false;
    } else {
      inFlight = !m.converged;   // the server keeps refining this still frame
      if (pendingInteractive || wantStill) inFlight = false;
      if (m.seq >= stillSeq) $("pending").hidden = true;
    }
    label(m);
    reflect(m);
    showTimings(m);
    pump();
  }

  // What the frame on screen is: a drag preview, refining step k of n, or converged -- for the
  // mode, transfer function and light it was rendered with.
  function label(m) {
    const r = m.rendered || {};
    const kind = m.interactive ? "preview" : m.converged ? "converged" : "refining";
    const pct = m.converged ? 100 : m.total > 0 ? Math.min(99, Math.floor(100 * m.step / m.total)) : 0;
    $("progress").value = pct;
    $("progress").dataset.kind = kind;
    // a DICOMweb series still being fetched: the frame is of the instances in so far (the socket sends
    // the next preview, then the complete volume, by itself)
    const fetched = m.preview ? `preview · ${m.preview.instances_in} of ${m.preview.instances_total} instances` : "";
    $("progress-text").textContent = (fetched ? fetched + " · " : "") + (kind === "preview" ? "drag preview (low resolution)" :
      kind === "converged" ? "converged" : `refining ${m.step}/${m.total}`);
    const tf = (m.tf && m.tf.name) || "edited transfer function";
    const windowed = r.tf_shift || (r.tf_scale !== undefined && r.tf_scale !== 1) ? " (windowed)" : "";
    const gop = m.tf && m.tf.gradient_opacity ? " + gradient opacity" : "";
    // the light only where the frame's mode reads its direction (not in emission, LAO or a projection);
    // its sliders are off there, as they would change nothing
    const unlit = modeLit[r.mode] === false;
    const light = unlit ? "" : ` · light ${Math.round(r.light_azimuth)}°/${Math.round(r.light_elevation)}°`;
    $("light-panel").disabled = unlit;
    $("light-panel").title = unlit ? `${modeLabels[r.mode] || r.mode} does not use the light's direction` : "";
    $("frame-label").textContent = `${modeLabels[r.mode] || r.mode} · ${tf}${windowed}${gop}${light} · ${volumeName}` +
      (fetched ? ` · ${fetched}` : "");
    orient(m.axes);
    frameView = m.view || null;
    markPoint();
    Object.assign(img.dataset, { frames: String(frameCount), kind, converged: String(kind === "converged"),
                                 step: String(m.step), total: String(m.total), mode: r.mode || "",
                                 preset: (m.tf && m.tf.name) || "", seq: String(m.seq), fetchPreview: fetched });
    $("progress").dataset.converged = img.dataset.converged;
    $("save").disabled = !(kind === "converged" && m.format === "png");
  }

  // The crosshair point marked in the 3D view: projected with the camera the frame on screen was cast
  // with (the status's `view`: eye, right, up, forward in the world's mm, the image plane's half
  // sizes, as raycast.comp's rays), shown with the slices (2x2) or once the point has moved.
  let frameView = null;
  function markPoint() {
    const mark = $("point-3d"), v = frameView;
    let at = null;
    if (v && (view.layout === "2x2" || view.point.some((c) => c !== 0))) {
      const d = view.point.map((c, i) => c - v.eye[i]), depth = dot(d, v.forward);
      if (v.orthographic) at = [dot(d, v.right) / v.half_w, dot(d, v.up) / v.half_h];
      else if (depth > 0) at = [dot(d, v.right) / (depth * v.half_w), dot(d, v.up) / (depth * v.half_h)];
    }
    const inside = at && Math.abs(at[0]) <= 1 && Math.abs(at[1]) <= 1;
    mark.hidden = !inside;
    if (!inside) { delete mark.dataset.x; delete mark.dataset.y; return; }
    const x = (at[0] + 1) / 2, y = (1 - at[1]) / 2;   // of the frame's width and height, from its top left
    Object.assign(mark.style, { left: `${100 * x}%`, top: `${100 * y}%` });
    Object.assign(mark.dataset, { x: x.toFixed(4), y: y.toFixed(4) });
  }

  // Patient directions at the 3D view's edges, from the camera the frame on screen was rendered with
  // (the status's `axes`: its screen right and up in LPS).
  function orient(axes) {
    for (const span of stage.querySelectorAll(".orient")) {
      const v = !axes ? null : { right: axes.right, left: axes.right.map((c) => -c),
                                  top: axes.up, bottom: axes.up.map((c) => -c) }[span.dataset.edge];
      span.textContent = v ? directionLetters(v) : "";
    }
    drawCube(axes);
  }
  // A small cube in the corner, turned as the patient is in the frame: its faces that face the viewer
  // (data-faces lists them, the most facing first) carry their letters where a letter fits in the
  // face as seen (data-lettered): a face seen nearly edge-on (the top at elevation 10) stays plain.
  function drawCube(axes) {
    const c = $("orientation-cube"), dpr = devicePixelRatio || 1, size = 64;
    c.width = c.height = Math.round(size * dpr);
    const g = c.getContext("2d");
    g.setTransform(dpr, 0, 0, dpr, 0, 0);
    g.clearRect(0, 0, size, size);
    if (!axes) { c.dataset.faces = ""; return; }
    const { right, up } = axes;
    const towards = [right[1] * up[2] - right[2] * up[1], right[2] * up[0] - right[0] * up[2],
                     right[0] * up[1] - right[1] * up[0]];   // right x up: from the volume towards the viewer
    const at = (v) => [size / 2 + 17 * dot(v, right), size / 2 - 17 * dot(v, up)];
    const faces = [];
    for (let a = 0; a < 3; a++) {
      for (const sign of [-1, 1]) {
        const n = [0, 0, 0];
        n[a] = sign;
        const facing = dot(n, towards);
        if (facing <= 0.05) continue;
        // the face's square: its four corners n + (+-u) + (+-w) of the other two axes
        const [u, w] = [0, 1, 2].filter((b) => b !== a);
        const corner = (su, sw) => { const v = n.slice(); v[u] = su; v[w] = sw; return at(v); };
        faces.push({ letter: LETTERS[a][sign > 0 ? 1 : 0], facing, quad: [corner(-1, -1), corner(1, -1), corner(1, 1), corner(-1, 1)],
                     centre: at(n) });
      }
    }
    faces.sort((p, q) => p.facing - q.facing);   // the most facing drawn last
    for (const f of faces) {
      g.beginPath();
      f.quad.forEach(([x, y], i) => (i ? g.lineTo(x, y) : g.moveTo(x, y)));
      g.closePath();
      g.fillStyle = `rgba(79, 163, 255, ${0.25 + 0.45 * f.facing})`;
      g.fill();
      g.strokeStyle = "#cfe3ff";
      g.lineWidth = 1;
      g.stroke();
      if (f.facing < LETTER_FITS) continue;
      g.fillStyle = "#fff";
      g.font = "600 12px system-ui, sans-serif";
      g.textAlign = "center";
      g.textBaseline = "middle";
      g.fillText(f.letter, ...f.centre);
    }
    faces.reverse();
    c.dataset.faces = faces.map((f) => f.letter).join(",");
    c.dataset.lettered = faces.filter((f) => f.facing >= LETTER_FITS).map((f) => f.letter).join(",");
  }
  const LETTER_FITS = 0.3;   // a face's 34 px edge foreshortened to 10 px: a 12 px letter's capital (9 px) fits
  const LETTERS = [["R", "L"], ["A", "P"], ["I", "S"]];   // each LPS axis: its negative end, its positive end
  function directionLetters(v) {   // "L", or "LA" for an oblique direction: its main axes, the largest first
    return [0, 1, 2].filter((a) => Math.abs(v[a]) > 0.3).sort((a, b) => Math.abs(v[b]) - Math.abs(v[a]))
      .map((a) => LETTERS[a][v[a] > 0 ? 1 : 0]).join("");
  }

  // The controls follow the frame's own parameters where the user is not changing them.
  function reflect(m) {
    const r = m.rendered || {};
    if (m.tf && m.tf.window) {
      const [level, width] = m.tf.window;
      base = { level: level - (r.tf_shift || 0), width: width / (r.tf_scale || 1) };
      if (!windowDrag && document.activeElement !== $("wl-level") && document.activeElement !== $("wl-width")) {
        $("wl-level").value = +level.toFixed(1);
        $("wl-width").value = +width.toFixed(1);
      }
      editor.setPoints(m.tf.points);
      const gop = m.tf.gradient_opacity || (view.tf && view.tf.gradient_opacity);   // a frame of it, or on its way
      if (m.tf.gradient_opacity) gopEditor.setPoints(m.tf.gradient_opacity);
      $("gop-on").checked = !!gop;
      $("gop-editor").hidden = !gop;
      tfShading = Object.fromEntries(["ambient", "diffuse", "specular", "specular_power"]
        .filter((k) => typeof m.tf[k] === "number").map((k) => [k, m.tf[k]]));
    }
    if (!m.interactive && m.tf && !view.tf && !view.preset) {
      $("preset").options[0].textContent = `${m.tf.name} (modality default)`;   // the name first: the select cuts the end
    }
    for (const input of $("shading").querySelectorAll("input")) {
      const name = input.dataset.name;
      if (r[name] !== undefined && r[name] !== null && document.activeElement !== input) {
        input.value = r[name];
        input.nextElementSibling.textContent = (+r[name]).toFixed(input.step < 1 ? 2 : 0);
      }
    }
  }

  function showTimings(m) {
    const rows = Object.entries(m.timings || {}).map(
      ([k, v]) => `<tr><td>${k}</td><td>${v.toFixed(1)}</td></tr>`).join("");
    $("timings").tBodies[0].innerHTML = rows;
    $("frame-info").textContent = `${m.width}×${m.height} ${m.format || ""} · ${((m.bytes || 0) / 1024).toFixed(0)} KiB`;
    const r = m.rendered || view;   // the camera of the frame on screen
    $("camera-text").textContent =
      `az ${r.azimuth.toFixed(0)}° · el ${r.elevation.toFixed(0)}° · zoom ${r.zoom.toFixed(2)}` +
      (r.pan_x || r.pan_y ? ` · pan ${r.pan_x.toFixed(2)}, ${r.pan_y.toFixed(2)}` : "");
  }

  // --- pointer, touch and keyboard on the picture --------------------------------------------------
  // one pointer: orbit (shift: light, right button or ctrl: window/level, middle button or alt: pan);
  // two (touch): pinch to zoom, move both to pan
  const pointers = new Map();
  let gesture = null, windowDrag = false;
  const wrap = (a) => ((a + 180) % 360 + 360) % 360 - 180;
  const clamp = (v, lo, hi) => Math.min(hi, Math.max(lo, v));
  const pinch = () => {
    const [a, b] = [...pointers.values()];
    return { d: Math.hypot(a.x - b.x, a.y - b.y), x: (a.x + b.x) / 2, y: (a.y + b.y) / 2 };
  };
  stage.addEventListener("contextmenu", (e) => e.preventDefault());
  stage.addEventListener("pointerdown", (e) => {
    stage.setPointerCapture(e.pointerId);
    stage.focus();
    pointers.set(e.pointerId, { x: e.clientX, y: e.clientY });
    if (pointers.size === 2) gesture = { kind: "pinch", ...pinch() };
    else if (pointers.size === 1) {
      const kind = e.button === 2 || e.ctrlKey ? "window" : e.button === 1 || e.altKey ? "pan" :
        e.shiftKey ? "light" : "orbit";
      gesture = { kind };
      windowDrag = kind === "window";
    }
    stage.dataset.gesture = gesture ? gesture.kind : "";
    e.preventDefault();
  });
  stage.addEventListener("pointermove", (e) => {
    const p = pointers.get(e.pointerId);
    if (!p || !gesture) return;
    const dx = e.clientX - p.x, dy = e.clientY - p.y;
    p.x = e.clientX; p.y = e.clientY;
    switch (gesture.kind) {
      case "pinch": {
        if (pointers.size < 2) return;
        const now = pinch();
        if (gesture.d > 0 && now.d > 0) view.zoom = clamp(view.zoom * now.d / gesture.d, 0.1, 20);
        view.pan_x = clamp(view.pan_x - (now.x - gesture.x) / CELL, -10, 10);
        view.pan_y = clamp(view.pan_y + (now.y - gesture.y) / CELL, -10, 10);
        Object.assign(gesture, now);
        return interactive();
      }
      case "light":
        view.light_azimuth = wrap(view.light_azimuth + dx * 0.5);
        view.light_elevation = clamp(view.light_elevation - dy * 0.5, -89, 89);
        syncLightInputs();
        return interactive(true);
      case "window":
        windowBy(dy * 0.002, Math.exp(dx * 0.005));
        return interactive(true);
      case "pan":
        view.pan_x = clamp(view.pan_x - dx / CELL, -10, 10);
        view.pan_y = clamp(view.pan_y + dy / CELL, -10, 10);
        return interactive();
      default:
        view.azimuth = wrap(view.azimuth - dx * 0.4);
        view.elevation = clamp(view.elevation + dy * 0.4, -89, 89);
        return interactive();
    }
  });
  const endPointer = (e) => {
    if (!pointers.delete(e.pointerId)) return;
    if (pointers.size === 1 && gesture && gesture.kind === "pinch") { gesture = { kind: "orbit" }; return; }
    if (pointers.size === 0 && gesture) {
      gesture = null; windowDrag = false;
      stage.dataset.gesture = "";
      still();
    }
  };
  stage.addEventListener("pointerup", endPointer);
  stage.addEventListener("pointercancel", endPointer);
  stage.addEventListener("wheel", (e) => {
    e.preventDefault();
    view.zoom = clamp(view.zoom * Math.exp(-e.deltaY * 0.001), 0.1, 20);
    settle();
  }, { passive: false });
  stage.addEventListener("dblclick", resetView);
  $("reset").addEventListener("click", resetView);
  // the six standard views: the camera on the patient's anterior, posterior, left ... side
  const VIEWS_FROM = { A: [0, 0], P: [180, 0], L: [90, 0], R: [-90, 0], S: [0, 90], I: [0, -90] };
  for (const b of document.querySelectorAll("#standard-views button")) {
    b.addEventListener("click", () => {
      [view.azimuth, view.elevation] = VIEWS_FROM[b.dataset.viewFrom];
      view.pan_x = view.pan_y = 0;
      still();
    });
  }
  function resetView() { Object.assign(view, HOME); still(); }

  // arrows orbit (shift: larger steps), + and - zoom, R resets; not while typing in a field
  document.addEventListener("keydown", (e) => {
    if (e.target.closest && e.target.closest("input, select, textarea, dialog, canvas, .slice") || e.metaKey || e.ctrlKey || e.altKey) return;
    const step = e.shiftKey ? 15 : 5;
    switch (e.key) {
      case "ArrowLeft": view.azimuth = wrap(view.azimuth + step); break;
      case "ArrowRight": view.azimuth = wrap(view.azimuth - step); break;
      case "ArrowUp": view.elevation = clamp(view.elevation - step, -89, 89); break;
      case "ArrowDown": view.elevation = clamp(view.elevation + step, -89, 89); break;
      case "+": case "=": view.zoom = clamp(view.zoom * 1.15, 0.1, 20); break;
      case "-": case "_": view.zoom = clamp(view.zoom / 1.15, 0.1, 20); break;
      case "r": case "R": resetView(); e.preventDefault(); return;
      default: return;
    }
    e.preventDefault();
    settle();
  });

  // --- window / level and the transfer-function editor ---------------------------------------------
  // tf_shift / tf_scale move and stretch the TF about its window's level (the service's
  // TransferFunction.windowed); `base` is the window before them, from the last frame.
  function windowBy(dLevelFraction, widthFactor) {
    const width = base ? base.width : 1000;
    view.tf_shift += dLevelFraction * width * view.tf_scale;
    view.tf_scale = clamp(view.tf_scale * widthFactor, 0.01, 100);
    showWindow();
  }
  function showWindow() {
    if (!base) return;
    $("wl-level").value = +(base.level + view.tf_shift).toFixed(1);
    $("wl-width").value = +(base.width * view.tf_scale).toFixed(1);
  }
  for (const id of ["wl-level", "wl-width"]) {
    $(id).addEventListener("change", () => {
      if (!base) return;
      const level = +$("wl-level").value, width = +$("wl-width").value;
      if (!Number.isFinite(level) || !(width > 0)) { showWindow(); return; }
      view.tf_shift = level - base.level;
      view.tf_scale = clamp(width / base.width, 0.01, 100);
      showWindow();
      still();
    });
  }
  $("wl-reset").addEventListener("click", () => { view.tf_shift = 0; view.tf_scale = 1; showWindow(); still(); });

  // An edit takes the curve as drawn (the window applied) as the new, inline TF, with the shading
  // defaults of the TF on screen (a preset's ambient, diffuse, specular), so the light stays.
  // The gradient opacity (its own small curve, on with its box) goes with the curve into the TF.
  // Its numbers to 6 significant digits, so that the link carries 61.35, not 61.349999999999994.
  let tfShading = {};
  const short = (points) => points.map((p) => p.map((c) => +c.toPrecision(6)));
  function editTF(final) {
    view.tf = { ...tfShading, points: short(editor.points) };
    if ($("gop-on").checked) view.tf.gradient_opacity = short(gopEditor.points);
    view.tf_shift = 0; view.tf_scale = 1;
    $("preset").value = "";
    $("preset").options[0].textContent = "edited (see the curve)";
    if (final) still(); else interactive(true);
  }
  const editor = $("tf-editor").editor = new window.TFEditor($("tf-editor"), (points, final) => editTF(final));
  // the gradient magnitude (the volume's units per mm) the GPU's table spans: its value range / 8
  // (gpu/gradient_opacity.py GRADIENT_SCALE); a larger magnitude reads the last point
  const GRADIENT_SCALE = 8;
  const gopEditor = $("gop-editor").editor = new window.GradientOpacityEditor($("gop-editor"), (points, final) => editTF(final));
  $("gop-on").addEventListener("change", () => {
    $("gop-editor").hidden = !$("gop-on").checked;
    if ($("gop-on").checked && !gopEditor.points.length) {   // flat matter removed, strong boundaries kept
      const max = gopEditor.max;
      gopEditor.setPoints([[0, 0], [0.15 * max, 0], [0.5 * max, 1], [max, 1]]);
    }
    gopEditor.draw();
    editTF(true);
  });
  // the colour picker colours the point picked on the curve
  const hex = (p) => "#" + p.slice(1, 4).map((c) => Math.round(clamp(c, 0, 1) * 255).toString(16).padStart(2, "0")).join("");
  editor.onSelect = (p) => {
    $("tf-colour").disabled = !p;
    if (p) $("tf-colour").value = hex(p);
  };
  const pickedColour = () => [1, 3, 5].map((i) => parseInt($("tf-colour").value.slice(i, i + 2), 16) / 255);
  $("tf-colour").addEventListener("input", () => editor.setColour(pickedColour(), false));
  $("tf-colour").addEventListener("change", () => editor.setColour(pickedColour(), true));
  async function loadHistogram() {
    try {
      const h = await (await api(`volumes/${enc(view.volume)}/histogram?bins=128`)).json();
      editor.setHistogram(h);
      gopEditor.setMaximum((h.range[1] - h.range[0]) / GRADIENT_SCALE);
    } catch (err) {
      note(`histogram: ${err.message}`, "error");
    }
  }

  // --- crop box: x towards the patient's left, y posterior, z superior (0..1 each) ------------------
  const cropRows = [...document.querySelectorAll("#crop-panel .crop")];
  function syncCrop() {
    for (const row of cropRows) {
      const a = +row.dataset.axis, [lo, hi] = row.querySelectorAll("input");
      lo.value = Math.round(view.clip_min[a] * 100);
      hi.value = Math.round(view.clip_max[a] * 100);
    }
  }
  for (const row of cropRows) {
    const a = +row.dataset.axis, [lo, hi] = row.querySelectorAll("input");
    const read = (moved) => {
      let l = +lo.value, h = +hi.value;
      if (h - l < 2) { if (moved === lo) l = h - 2; else h = l + 2; }   // keep a slab, never an empty box
      view.clip_min[a] = clamp(l, 0, 98) / 100;
      view.clip_max[a] = clamp(h, 2, 100) / 100;
      syncCrop();
    };
    for (const input of [lo, hi]) {
      input.addEventListener("input", () => { read(input); interactive(); });
      input.addEventListener("change", () => { read(input); still(); });
    }
  }
  $("crop-reset").addEventListener("click", () => { view.clip_min = [0, 0, 0]; view.clip_max = [1, 1, 1]; syncCrop(); still(); });

  // --- layout: one view (the tabs pick it) or the three planes and the 3D view ----------------------
  function applyLayout() {
    const lay = layout();
    const views = $("views");
    views.dataset.layout = lay;
    CELL = cellEdge();
    views.style.setProperty("--cell", CELL + BORDERS + "px");
    for (const cell of views.querySelectorAll(".cell")) cell.hidden = lay === "1x1" && cell.dataset.view !== view.show;
    for (const b of document.querySelectorAll("#view-tabs button")) {
      b.setAttribute("aria-selected", String(b.dataset.show === view.show));
    }
    $("view-tabs").hidden = lay === "2x2";
    $("layout").textContent = lay === "2x2" ? "1×1" : "2×2";
    $("slab-row").hidden = lay === "1x1" && view.show === "3d";   // for the slices
    $("standard-views").hidden = lay === "1x1" && view.show !== "3d";   // for the 3D view
    $("frame-label").hidden = lay === "1x1" && view.show !== "3d";   // it says the 3D frame's mode and TF, not a slice's
    const width = (lay === "2x2" ? 2 : 1) * (CELL + BORDERS) + (lay === "2x2" ? 4 : 0);
    for (const id of ["progress-row", "frame-label", "message"]) $(id).style.maxWidth = width + "px";
    for (const sl of Object.values(slices)) {
      if (sl.cell.hidden) { sl.geom = null; sl.img.removeAttribute("src"); }
    }
    loadSlices();
    markPoint();
  }
  $("layout").addEventListener("click", () => {
    view.layout = view.layout === "2x2" ? "1x1" : "2x2";
    relayout();
  });
  for (const b of document.querySelectorAll("#view-tabs button")) {
    b.addEventListener("click", () => { view.show = b.dataset.show; relayout(); });
  }
  $("slab").value = view.slab[0];
  $("slab-mode").value = view.slab[1];
  for (const id of ["slab", "slab-mode"]) {
    $(id).addEventListener("change", () => {
      const mm = +$("slab").value;
      view.slab = [Number.isFinite(mm) && mm > 0 ? Math.min(mm, 500) : 0, $("slab-mode").value];
      loadSlices();
      history.replaceState(null, "", "?" + viewQuery());
    });
  }
  function relayout() {   // a new layout, window size or screen: a still of the new frame size if it changed
    const before = frameEdge();
    applyLayout();
    history.replaceState(null, "", "?" + viewQuery());
    if (frameEdge() !== before) still();
  }
  let resizeTimer = null;
  addEventListener("resize", () => { clearTimeout(resizeTimer); resizeTimer = setTimeout(relayout, 200); });

  // --- slices: the three planes through the crosshair point (GET /volumes/{id}/slice) ----------------
  // The point is in mm of the centred LPS frame (the render camera's); each slice says where its picture
  // lies (X-Voxlight-Slice: pixel (0, 0)'s centre and a pixel's step along x and y), so a click maps to
  // a point and the point to each picture.  A slice request at a time per plane, the newest next.
  const PLANES = ["axial", "coronal", "sagittal"];
  const PLANE_NORMALS = { axial: [0, 0, 1], coronal: [0, 1, 0], sagittal: [1, 0, 0] };
  const PLANE_COLOURS = { axial: "#e05555", coronal: "#55c055", sagittal: "#d8d050" };
  let volumeInfo = null;   // the record of the volume on screen: its shape and spacing
  const slices = Object.fromEntries(PLANES.map((plane) => {
    const cell = document.querySelector(`.slice[data-plane=${plane}]`);
    const im = Object.assign(document.createElement("img"), { alt: `${plane} slice`, draggable: false });
    const canvas = document.createElement("canvas");
    const label = Object.assign(document.createElement("span"), { className: "slice-label" });
    const windowText = Object.assign(document.createElement("span"), { className: "slice-window" });
    const slabText = Object.assign(document.createElement("span"), { className: "slice-slab" });
    const edges = ["left", "right", "top", "bottom"].map((edge) => {
      const span = Object.assign(document.createElement("span"), { className: "orient" });
      span.dataset.edge = edge;
      return span;
    });
    cell.append(im, canvas, label, windowText, slabText, ...edges);
    return [plane, { plane, cell, img: im, canvas, label, windowText, slabText, geom: null, busy: false, again: false,
                     url: null }];
  }));
  const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];

  function sliceQuery(plane) {
    const q = new URLSearchParams({ plane, position: view.point.map((v) => +v.toFixed(2)).join(","), format: "png" });
    if (view.slice_window) { q.set("level", +view.slice_window[0].toFixed(1)); q.set("width", +view.slice_window[1].toFixed(1)); }
    if (view.slab[0] > 0) { q.set("thickness", view.slab[0]); q.set("slab", view.slab[1]); }
    const seg = segs.fields();   // the segmentation drawn over the slices too
    if (seg.segmentation) { q.set("segmentation", seg.segmentation); if (seg.labels) q.set("labels", seg.labels); }
    return q;
  }
  async function loadSlice(sl) {
    if (sl.cell.hidden || !volumeInfo) return;
    if (sl.busy) { sl.again = true; return; }
    sl.busy = true;
    const volume = view.volume;
    try {
      const resp = await api(`volumes/${enc(volume)}/slice?${sliceQuery(sl.plane)}`);
      const geom = JSON.parse(resp.headers.get("X-Voxlight-Slice"));
      const blob = await resp.blob();
      if (volume !== view.volume) return;   // a late slice of the previous volume
      const u = URL.createObjectURL(blob);
      await new Promise((done) => { sl.img.onload = sl.img.onerror = done; sl.img.src = u; });
      if (sl.url) URL.revokeObjectURL(sl.url);
      sl.url = u;
      sl.geom = geom;
      drawSlice(sl);
    } catch (err) {
      note(`${sl.plane} slice: ${err.message}`, "error");
    } finally {
      sl.busy = false;
      if (sl.again) { sl.again = false; loadSlice(sl); }
    }
  }
  function loadSlices(except = null) { for (const sl of Object.values(slices)) if (sl !== except) loadSlice(sl); }
  async function openSlices(id, rec) {
    volumeInfo = null;
    for (const sl of Object.values(slices)) { sl.geom = null; sl.img.removeAttribute("src"); drawSlice(sl); }
    if (fetching === id) return;   // "slices after the fetch" (openVolume)
    try {
      volumeInfo = rec && rec.spacing ? rec : await (await api(`volumes/${enc(id)}`)).json();
    } catch (err) {
      note(`volume ${id}: ${err.message}`, "error");
      return;
    }
    if (id !== view.volume) return;
    if (!keepPoint) { view.point = [0, 0, 0]; view.slice_window = null; }
    keepPoint = false;
    view.point = clampPoint(view.point);
    loadSlices();
  }
  let keepPoint = true;   // the first volume keeps the link's point and slice window

  // The point stays within the voxel centres of the volume.
  function clampPoint(p) {
    if (!volumeInfo) return p;
    return p.map((v, a) => {
      const half = (volumeInfo.shape[a] - 1) * volumeInfo.spacing[a] / 2;
      return clamp(v, -half, half);
    });
  }
  // where a slice's picture lies in its cell (object-fit: contain), and its pixels <-> mm
  function placement(sl) {
    const g = sl.geom, w = sl.cell.clientWidth, h = sl.cell.clientHeight;
    const scale = Math.min(w / g.width, h / g.height);
    return { scale, x0: (w - g.width * scale) / 2, y0: (h - g.height * scale) / 2 };
  }
  function toScreen(sl, p) {
    const g = sl.geom, k = placement(sl), d = p.map((v, i) => v - g.origin_mm[i]);
    const c = dot(d, g.column_mm) / dot(g.column_mm, g.column_mm), r = dot(d, g.row_mm) / dot(g.row_mm, g.row_mm);
    return [k.x0 + (c + 0.5) * k.scale, k.y0 + (r + 0.5) * k.scale];
  }
  function toPoint(sl, x, y) {
    const g = sl.geom, k = placement(sl);
    const c = (x - k.x0) / k.scale - 0.5, r = (y - k.y0) / k.scale - 0.5;
    return g.origin_mm.map((o, i) => o + c * g.column_mm[i] + r * g.row_mm[i]);
  }
  // the crosshair (where the other two planes cut this one: a line through the point each, in their
  // colours) and the patient directions at the edges
  function drawSlice(sl) {
    const { canvas, geom: g } = sl;
    const w = sl.cell.clientWidth, h = sl.cell.clientHeight, dpr = devicePixelRatio || 1;
    canvas.width = Math.round(w * dpr);
    canvas.height = Math.round(h * dpr);
    const ctx = canvas.getContext("2d");
    ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
    ctx.clearRect(0, 0, w, h);
    const edges = Object.fromEntries([...sl.cell.querySelectorAll(".orient")].map((e) => [e.dataset.edge, e]));
    if (!g) {
      for (const e of Object.values(edges)) e.textContent = "";
      sl.label.textContent = sl.windowText.textContent = sl.slabText.textContent = "";
      if (fetching === view.volume) sl.label.textContent = "slices after the fetch";   // see openVolume
      return;
    }
    const [x, y] = toScreen(sl, view.point);
    for (const other of PLANES) {
      if (other === sl.plane) continue;
      const n = PLANE_NORMALS[other];   // its line runs across the picture's axis along which n lies
      const vertical = Math.abs(dot(n, g.column_mm)) > Math.abs(dot(n, g.row_mm));
      ctx.strokeStyle = PLANE_COLOURS[other];
      ctx.lineWidth = 1;
      ctx.beginPath();
      if (vertical) { ctx.moveTo(x, 0); ctx.lineTo(x, h); } else { ctx.moveTo(0, y); ctx.lineTo(w, y); }
      ctx.stroke();
    }
    const neg = (v) => v.map((c) => -c);
    edges.left.textContent = directionLetters(neg(g.column_mm));
    edges.right.textContent = directionLetters(g.column_mm);
    edges.top.textContent = directionLetters(neg(g.row_mm));
    edges.bottom.textContent = directionLetters(g.row_mm);
    const along = PLANE_NORMALS[sl.plane].findIndex((c) => c !== 0);
    sl.label.textContent = `${sl.plane} ${view.point[along].toFixed(1)} mm`;
    const how = g.slab && $("slab-mode").querySelector(`[value=${g.slab}]`);
    sl.slabText.textContent = g.slab ? `${how ? how.textContent : g.slab} ${+g.thickness_mm.toFixed(1)} mm` : "";
    sl.windowText.textContent = `L ${+g.window[0].toFixed(0)} W ${+g.window[1].toFixed(0)}`;
    sl.cell.dataset.point = view.point.map((c) => c.toFixed(2)).join(",");
  }
  const SCROLL_PX = 8;   // two fingers' travel (CSS px) per slice
  function pointMoved(from) {   // the other planes move to the point; this one's crosshair follows it
    drawSlice(from);
    markPoint();
    loadSlices(from);
    history.replaceState(null, "", "?" + viewQuery());
  }
  for (const sl of Object.values(slices)) {
    const cell = sl.cell;
    let drag = null;
    const at = (e) => {
      const box = cell.getBoundingClientRect();
      return [e.clientX - box.left - cell.clientLeft, e.clientY - box.top - cell.clientTop];
    };
    const touches = new Map();   // touch pointer id -> its clientY: two fingers moved up or down scroll
    const fingersY = () => [...touches.values()].reduce((a, b) => a + b, 0) / touches.size;
    cell.addEventListener("contextmenu", (e) => e.preventDefault());
    cell.addEventListener("pointerdown", (e) => {
      if (!sl.geom) return;
      cell.setPointerCapture(e.pointerId);
      cell.focus();
      if (e.pointerType === "touch") touches.set(e.pointerId, e.clientY);
      if (touches.size === 2) { drag = { kind: "scroll", y: fingersY(), moved: 0 }; e.preventDefault(); return; }
      drag = e.button === 2 || e.ctrlKey ? { kind: "window", x: e.clientX, y: e.clientY } : { kind: "point" };
      if (drag.kind === "point") { view.point = clampPoint(toPoint(sl, ...at(e))); pointMoved(sl); }
      e.preventDefault();
    });
    cell.addEventListener("pointermove", (e) => {
      if (touches.has(e.pointerId)) touches.set(e.pointerId, e.clientY);
      if (!drag || !sl.geom) return;
      if (drag.kind === "scroll") {   // a slice every SCROLL_PX of the fingers' travel, up: the next one
        if (touches.size < 2) return;
        const y = fingersY();
        drag.moved += y - drag.y; drag.y = y;
        for (; Math.abs(drag.moved) >= SCROLL_PX; drag.moved -= Math.sign(drag.moved) * SCROLL_PX) scroll(drag.moved < 0 ? 1 : -1);
        return;
      }
      if (drag.kind === "point") { view.point = clampPoint(toPoint(sl, ...at(e))); pointMoved(sl); return; }
      // as on the 3D view: horizontal changes the width, vertical the level (down raises it)
      const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
      drag.x = e.clientX; drag.y = e.clientY;
      const [level, width] = view.slice_window || sl.geom.window;
      view.slice_window = [level + dy * 0.002 * width, clamp(width * Math.exp(dx * 0.005), 1e-3, 1e6)];
      loadSlices();
    });
    const end = (e) => {
      touches.delete(e.pointerId);
      if (drag && !(drag.kind === "scroll" && touches.size)) { drag = null; history.replaceState(null, "", "?" + viewQuery()); }
    };
    cell.addEventListener("pointerup", end);
    cell.addEventListener("pointercancel", end);
    // wheel or arrow keys: the next or previous slice (a voxel along the plane's normal)
    const scroll = (dir) => {
      if (!sl.geom || !volumeInfo) return;
      const n = sl.geom.normal;
      const step = n.reduce((sum, c, a) => sum + Math.abs(c) * volumeInfo.spacing[a], 0);
      view.point = clampPoint(view.point.map((v, a) => v + dir * step * n[a]));
      loadSlice(sl);
      for (const other of Object.values(slices)) if (other !== sl && other.geom) drawSlice(other);
      history.replaceState(null, "", "?" + viewQuery());
    };
    cell.addEventListener("wheel", (e) => { e.preventDefault(); scroll(e.deltaY > 0 ? -1 : 1); }, { passive: false });
    cell.addEventListener("keydown", (e) => {
      const dir = { ArrowUp: 1, PageUp: 1, ArrowDown: -1, PageDown: -1 }[e.key];
      if (dir) { e.preventDefault(); scroll(dir); }
    });
  }

  // --- light --------------------------------------------------------------------------------------
  function syncLightInputs() {
    $("light-az").value = view.light_azimuth; $("light-el").value = view.light_elevation;
    $("light-az-out").textContent = view.light_azimuth.toFixed(0) + "°";
    $("light-el-out").textContent = view.light_elevation.toFixed(0) + "°";
  }
  for (const id of ["light-az", "light-el"]) {
    const input = $(id);
    input.addEventListener("input", () => {
      view.light_azimuth = +$("light-az").value; view.light_elevation = +$("light-el").value;
      syncLightInputs(); interactive(true);
    });
    input.addEventListener("change", () => still());
  }

  // --- shading and quality: sliders for a few frame parameters, bounds and help from the API's own
  // schema (GET /openapi.json: the POST body, generated from the request model); they show the
  // values the frame on screen was rendered with
  const SHADING = { ambient: 1, diffuse: 2, specular: 2, shininess: 128, light_intensity: 4, lao_gain: 6,
                    exposure: 4, samples_per_voxel: 4, lao_directions: 128 };   // name -> slider end
  async function loadShading() {
    let schema;
    try {
      const doc = await (await api("openapi.json")).json();
      schema = doc.components.schemas.RenderBody.properties;
      // how a slab may be combined: the slice endpoint's `slab` choices
      const slab = doc.paths["/volumes/{volume_id}/slice"].get.parameters.find((p) => p.name === "slab");
      const SLAB_LABELS = { mip: "MIP", minip: "MinIP" };
      for (const how of slab.schema.enum) {
        $("slab-mode").append(Object.assign(document.createElement("option"), { value: how, textContent: SLAB_LABELS[how] || how }));
      }
      if (!slab.schema.enum.includes(view.slab[1])) view.slab[1] = slab.schema.enum[0];
      $("slab-mode").value = view.slab[1];
      maxImage = (schema.width && schema.width.maximum) || maxImage;   // VOXLIGHT_MAX_IMAGE_SIZE
      for (const [home, keys] of [[HOME, ["azimuth", "elevation"]], [LIGHT_HOME, ["light_azimuth", "light_elevation"]]]) {
        for (const k of keys) {
          if (typeof (schema[k] || {}).default !== "number") continue;
          home[k] = schema[k].default;
          if (!params.has(k)) view[k] = home[k];
        }
      }
    } catch (err) {
      $("shading-panel").hidden = true;   // a service without its schema: the defaults it is
      return;
    }
    for (const [name, end] of Object.entries(SHADING)) {
      const s = schema[name];
      if (!s) continue;   // not a parameter of this service
      const number = s.anyOf ? s.anyOf.find((t) => t.type !== "null") || {} : s;
      const lo = number.minimum ?? number.exclusiveMinimum ?? 0, hi = Math.min(number.maximum ?? end, end);
      const label = document.createElement("label");
      label.title = s.description || name;
      label.textContent = name.replace(/_/g, " ") + " ";
      const input = Object.assign(document.createElement("input"), {
        type: "range", min: lo, max: hi, step: number.type === "integer" ? 1 : (hi - lo) / 100 });
      input.dataset.name = name;
      if (params.has(name) && Number.isFinite(+params.get(name))) view.shading[name] = +params.get(name);
      if (view.shading[name] !== undefined) input.value = view.shading[name];
      const out = document.createElement("output");
      label.append(input, out);
      $("shading").appendChild(label);
      input.addEventListener("input", () => {
        view.shading[name] = +input.value;
        out.textContent = (+input.value).toFixed(input.step < 1 ? 2 : 0);
      });
      input.addEventListener("change", () => still());
    }
  }
  $("shading-reset").addEventListener("click", () => { view.shading = {}; still(); });

  // --- mode, preset, volume, upload ---------------------------------------------------------------
  $("mode").addEventListener("change", () => {
    view.mode = $("mode").value;
    if (modeComposite[view.mode] === "dvr") lastShadedMode = view.mode;
    still();
  });
  // A preset made for a mode (CT-MIP, MR-MIP: GET /presets "mode") brings its mode; leaving it for
  // one made for any mode brings back the last mode that composites shaded samples.
  let presetModes = {}, modeComposite = {}, lastShadedMode = view.mode;
  function pickModeFor(preset) {
    const made = presetModes[preset];
    if (made) view.mode = made;
    else if (modeComposite[view.mode] !== "dvr") view.mode = lastShadedMode;
    $("mode").value = view.mode;
  }
  $("preset").addEventListener("change", () => {
    view.preset = $("preset").value; view.tf = null; view.tf_shift = 0; view.tf_scale = 1;
    $("preset").options[0].textContent = "default for modality";
    pickModeFor(view.preset);
    still();
  });
  $("emission").addEventListener("change", () => { view.emission = $("emission").checked; still(); });
  $("crop-light").addEventListener("change", () => { view.crop_light = $("crop-light").checked; still(); });
  $("volume").addEventListener("change", () => openVolume($("volume").value));

  // A new volume starts from its own default preset, window and crop -- except the first one,
  // which keeps the link's (a launch /?source=&study=&series= is opened by pacs.js).
  const launching = params.get("source") && params.get("study") && params.get("series");
  let keepLinkView = true, launched = null;
  // A DICOMweb series still being fetched (pacs.js) is opened with `fetchingName` and no record: its 3D
  // frames are the fetch's previews, marked so (label), and refine to the whole series by themselves;
  // its slices, histogram and segmentations wait for volumeFetched.  Slices are read at full resolution
  // and across the planes: a preview's slices not in yet are air, which reads as anatomy cut off.
  let fetching = null;   // the id of the volume opened while its series is fetched
  async function openVolume(id, rec, fetchingName = null) {
    fetching = fetchingName ? id : null;
    if (rec && ![...$("volume").options].some((o) => o.value === id)) {   // not listed (a passthrough series)
      $("volume").appendChild(volumeOption(rec));
    }
    view.volume = id;
    if (keepLinkView && launching) launched = id;
    if (!keepLinkView) {
      view.preset = ""; view.tf = null; view.tf_shift = 0; view.tf_scale = 1;
      view.clip_min = [0, 0, 0]; view.clip_max = [1, 1, 1];
      $("preset").value = "";
      $("preset").options[0].textContent = "default for modality";
    }
    keepLinkView = false;
    if (rec) note(`opened ${rec.name} (${rec.modality}, ${rec.shape.join("×")})`, "done");
    $("volume").value = id;
    // the previous volume's picture goes at once: nothing on screen claims to be this volume before it is
    const option = [...$("volume").options].find((o) => o.value === id);
    volumeName = (rec && rec.name) || fetchingName || (option && option.dataset.name) || id;
    const corrected = rec ? correctionNote(rec) : (option && option.dataset.corrected) || "";
    $("volume-note").textContent = corrected;
    $("volume-note").title = corrected && "the loader resampled the acquired slices onto a regular grid";
    base = null; shown = null;
    img.removeAttribute("src");
    orient(null);
    frameView = null;
    markPoint();
    $("save").disabled = true;
    $("progress").value = 0;
    $("progress").dataset.kind = "";
    $("progress-text").textContent = `loading ${volumeName}…`;
    $("frame-label").textContent = "";
    syncCrop();
    segs.forget(id);   // the last volume's segmentation is not this one's: before the first frame is asked for
    connect();
    if (fetching) { openSlices(id, null); return; }   // the slice cells say "slices after the fetch"
    await Promise.all([loadHistogram(), openSlices(id, rec), segs.open(id)]);
  }

  // The fetch of the volume opened with openVolume(id, null, name) ended: `rec` is the stored volume.
  // Its socket has already sent the complete volume's frame; the rest of the view follows.
  async function volumeFetched(id, rec) {
    if (fetching !== id || view.volume !== id) return openVolume(rec.id, rec);   // another id, or another view
    fetching = null;
    if (![...$("volume").options].some((o) => o.value === rec.id)) $("volume").appendChild(volumeOption(rec));
    $("volume").value = rec.id;
    volumeName = rec.name;
    note(`opened ${rec.name} (${rec.modality}, ${rec.shape.join("×")})`, "done");
    $("volume-note").textContent = correctionNote(rec);
    await Promise.all([loadHistogram(), openSlices(id, rec), segs.open(id)]);
  }

  $("file").addEventListener("change", async () => {
    const f = $("file").files[0];
    if (!f) return;
    const form = new FormData();
    form.append("file", f);
    $("upload-label").textContent = "Uploading…";
    note(`uploading ${f.name} (${(f.size / 1048576).toFixed(1)} MiB)…`, "task");
    try {
      const rec = await (await api("volumes", { method: "POST", body: form })).json();
      await loadVolumes();
      await openVolume(rec.id);
      note(`uploaded ${f.name}: ${rec.name} (${rec.modality}, ${rec.shape.join("×")})`, "done");
    } catch (err) {
      note(`upload of ${f.name} failed: ${err.message}`, "error");
    } finally {
      $("upload-label").textContent = "Upload…"; $("file").value = "";
    }
  });

  // The record's "corrected": what the loader resampled (a gantry tilt, irregular slice gaps), said
  // beside the volume's name so no one measures on the grid believing it is the scanner's.
  function correctionNote(rec) {
    const c = rec.corrected || {};
    const parts = [];
    if (c.gantry_tilt_deg !== undefined) parts.push(`gantry tilt ${c.gantry_tilt_deg}° corrected`);
    if (c.slice_gaps_mm) parts.push(`slice gaps ${c.slice_gaps_mm.join("–")} mm resampled to ${rec.spacing[2]} mm`);
    return parts.join(" · ");
  }

  function volumeOption(v) {
    const o = document.createElement("option");
    o.value = v.id;
    o.textContent = `${v.name} (${v.modality}, ${v.shape.join("×")})`;
    o.dataset.name = v.name;
    o.dataset.corrected = correctionNote(v);
    return o;
  }

  async function loadVolumes() {
    const vols = await (await api("volumes")).json();
    const sel = $("volume");
    sel.innerHTML = "";
    for (const v of vols) sel.appendChild(volumeOption(v));
    if (!vols.some((v) => v.id === view.volume) && vols.length) view.volume = vols[0].id;
    sel.value = view.volume;
  }

  async function loadPresets() {
    const presets = await (await api("presets")).json();
    for (const p of presets) {
      const o = document.createElement("option");
      o.value = o.textContent = p.name;
      if (p.mode) { presetModes[p.name] = p.mode; o.title = `made for the ${p.mode} mode`; }
      $("preset").appendChild(o);
    }
    $("preset").value = view.tf ? "" : view.preset;
  }

  async function loadModes() {
    const modes = await (await api("modes")).json();
    for (const m of modes) {
      const o = document.createElement("option");
      o.value = m.name;
      o.textContent = modeLabels[m.name] = m.label;
      modeComposite[m.name] = m.composite || "dvr";
      modeLit[m.name] = (m.terms || []).some((t) => LIGHT_TERMS.includes(t));
      o.title = m.description;
      $("mode").appendChild(o);
    }
    if (!modes.some((m) => m.name === view.mode) && modes.length) view.mode = modes[0].name;
    $("mode").value = view.mode;
    lastShadedMode = modeComposite[view.mode] === "dvr" ? view.mode : "scattering";
  }

  async function loadFormats() {   // what an upload may be: GET /formats
    const formats = (await (await api("formats")).json()).filter((f) => !f.needs_zip);
    // a browser matches the last extension only: ".nii.gz" is offered as ".gz"
    $("file").accept = [...new Set(formats.map((f) => "." + f.suffix.split(".").pop()))].join(",");
    $("file").parentElement.title = "upload a single " + formats.map((f) => f.suffix).join(", ") +
      " file (a .zip for a DICOM series or a header with its data file)";
  }

  // --- export: the converged PNG (the service wrote its parameters into it) and a link ----------------
  $("save").addEventListener("click", () => {
    if (!shown || $("save").disabled) return;
    const a = document.createElement("a");
    a.href = URL.createObjectURL(shown.blob);
    a.download = saveName(shown.m);
    document.body.appendChild(a);
    a.click();
    a.remove();
    setTimeout(() => URL.revokeObjectURL(a.href), 5000);
    note(`saved ${a.download} (its parameters are in its PNG text chunks)`, "done");
  });
  // one turn from this view: POST .../turntable (24 converged frames of at most 256 px: its work bound),
  // its body the view as a frame's, so an edited TF (and its gradient opacity) goes with it
  const TURN_EDGE = 256;
  $("save-turn").addEventListener("click", async () => {
    const m = message(false);
    const edge = Math.min(m.width, TURN_EDGE), format = $("turn-format").value;
    const body = { ...m, width: edge, height: edge, frames: 24, format };
    for (const k of ["interactive", "seq", "steps", "quality"]) delete body[k];
    $("save-turn").disabled = true;
    note(`rendering a turntable of 24 converged frames (${edge}×${edge}, ${format.toUpperCase()})…`, "task");
    try {
      const resp = await api(`volumes/${enc(view.volume)}/turntable`, {
        method: "POST", headers: { "Content-Type": "application/json" }, body: JSON.stringify(body) });
      const name = (/filename="([^"]+)"/.exec(resp.headers.get("Content-Disposition") || "") || [])[1] || `turntable.${format}`;
      const a = Object.assign(document.createElement("a"), { href: URL.createObjectURL(await resp.blob()), download: name });
      document.body.appendChild(a);
      a.click();
      a.remove();
      setTimeout(() => URL.revokeObjectURL(a.href), 5000);
      note(`saved ${name}`, "done");
    } catch (err) {
      note(`turntable: ${err.message}`, "error");
    } finally {
      $("save-turn").disabled = false;
    }
  });

  // volume name, mode and the date and time it was saved: "CT head_scattering_2026-12-20_0130.png"
  function saveName(m) {
    const d = new Date(), two = (n) => String(n).padStart(2, "0");
    const stamp = `${d.getFullYear()}-${two(d.getMonth() + 1)}-${two(d.getDate())}_${two(d.getHours())}${two(d.getMinutes())}`;
    // as the service's turntables (service/routes/export.py file_name): every run of other characters, spaces too, one "_"
    const trim = (t) => t.replace(/^[._-]+|[._-]+$/g, "");
    const safe = (t) => trim(trim(String(t).replace(/[^A-Za-z0-9.-]+/g, "_")).slice(0, 60)) || "volume";
    return `${safe(volumeName)}_${(m.rendered || {}).mode || view.mode}_${stamp}.png`;
  }
  $("copy-link").addEventListener("click", async () => {
    const link = viewLink();
    const field = $("link");
    field.value = link; field.hidden = false; field.select();
    try {
      await navigator.clipboard.writeText(link);
      note("link to this view copied", "done");
    } catch (_) {
      note("copy the link from the field below", "done");
    }
  });

  // --- start ----------------------------------------------------------------------------------------
  async function start() {
    const session = await (await fetch("session")).json();
    if (session.key_required && !session.signed_in) await signIn();
    $("sign-out").hidden = !session.key_required;
    $("emission").checked = view.emission;
    $("crop-light").checked = view.crop_light;
    applyLayout();
    syncLightInputs();
    syncCrop();
    await Promise.all([loadVolumes(), loadPresets(), loadModes(), loadFormats(), loadShading()]);
    syncLightInputs();   // the service's default light, unless the link has one
  }
  const ready = start();   // the lists (GET /volumes, /presets, /modes, /formats) are in place
  ready.then(() => { if (!launching) return openVolume(view.volume); })   // a launch: pacs.js opens the series
    .catch((err) => note(err.message, "error"));

  // For pacs.js (the PACS panel and launches from a radiology viewer).
  window.voxlightViewer = {
    api, openVolume, volumeFetched, ready,
    setStatus: (text, error = false) => note(text, error ? "error" : "task"),
    setPacsAuth(v) {
      pacsAuth = v || "";
      if (pacsAuth) sessionStorage.setItem("voxlight_pacs_auth", pacsAuth);
      else sessionStorage.removeItem("voxlight_pacs_auth");
    },
    pacsAuth: () => pacsAuth,
  };
})();
