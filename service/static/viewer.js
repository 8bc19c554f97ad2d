// voxlight viewer: plain JS, no build step.
//
// One WebSocket per volume (/volumes/{id}/ws).  While the user drags, the page
// sends "interactive" requests for small JPEG frames, one in flight at a time
// (the newest state is sent as soon as the previous frame arrives, so frames
// never pile up); on release it sends a "still" request for a full-size PNG,
// and the server keeps pushing refined frames until converged.  The progress
// bar shows refinement step / total and reaches 100% when converged.
"use strict";

(() => {
  const $ = (id) => document.getElementById(id);
  const url = new URL(location.href);
  const params = url.searchParams;

  // --- API key: ?api_key= once, then remembered in localStorage --------------
  let apiKey = params.get("api_key") || localStorage.getItem("voxlight_api_key") || "";
  if (params.get("api_key")) {
    localStorage.setItem("voxlight_api_key", apiKey);
    params.delete("api_key");
    history.replaceState(null, "", url.pathname + (params.toString() ? "?" + params : ""));
  }
  // A PACS credential for passthrough DICOMweb sources: typed into the PACS panel, or handed over by a
  // launching viewer in the fragment (#pacs_auth=..., never sent to a server); kept for this tab only.
  let pacsAuth = sessionStorage.getItem("voxlight_pacs_auth") || "";
  const fragment = new URLSearchParams(location.hash.slice(1));
  if (fragment.get("pacs_auth")) {
    pacsAuth = fragment.get("pacs_auth");
    sessionStorage.setItem("voxlight_pacs_auth", pacsAuth);
    history.replaceState(null, "", location.pathname + location.search);
  }
  const authHeaders = () => ({
    ...(apiKey ? { Authorization: "Bearer " + apiKey } : {}),
    ...(pacsAuth ? { "X-PACS-Authorization": pacsAuth } : {}),
  });

  async function api(path, opts = {}) {
    for (let attempt = 0; attempt < 2; attempt++) {
      const resp = await fetch(path, { ...opts, headers: { ...authHeaders(), ...(opts.headers || {}) } });
      const pacs401 = (resp.headers.get("WWW-Authenticate") || "").includes('realm="pacs"');
      if (resp.status === 401 && attempt === 0 && !pacs401) {   // (a PACS refusing passthrough credentials is not voxlight's key)
        const k = prompt("This voxlight service needs an API key:");
        if (!k) break;
        apiKey = k;
        localStorage.setItem("voxlight_api_key", k);
        continue;
      }
      if (!resp.ok) {
        let detail = resp.statusText;
        try { detail = (await resp.json()).detail || detail; } catch (_) { /* not JSON */ }
        throw new Error(`${resp.status}: ${detail}`);
      }
      return resp;
    }
    throw new Error("401: an API key is needed");
  }

  // --- state ------------------------------------------------------------------
  const SIZE = Math.min(512, Math.max(128, Math.floor(Math.min(innerWidth - 40, innerHeight - 140))));
  const initial = {
    azimuth: +(params.get("azimuth") || 0), elevation: +(params.get("elevation") || 0),
    zoom: +(params.get("zoom") || 1),
  };
  const view = {
    volume: params.get("volume") || "demo",
    mode: params.get("mode") || "lao_diffuse",   // the viewer's first mode; GET /modes lists them
    preset: params.get("preset") || "",
    ...initial,
    light_azimuth: +$("light-az").value, light_elevation: +$("light-el").value,
    emission: params.get("emission") === "1",
  };
  let interactiveScale = 0.4;     // fraction of SIZE used while dragging (adapted to the frame time)
  let ws = null, wsVolume = null, inFlight = false, pendingInteractive = false, wantStill = false;
  let meta = null;               // the JSON status preceding the next binary frame
  let frameCount = 0, lastUrl = null, seq = 0;

  const stage = $("stage"), img = $("frame");
  stage.style.width = stage.style.height = SIZE + "px";
  $("progress-row").style.width = SIZE + "px";
  $("emission").checked = view.emission;

  function setStatus(text, error = false) {
    $("status").textContent = text;
    $("status").classList.toggle("error", error);
  }

  function message(interactive, lightDrag = false) {
    const w = interactive ? Math.max(64, Math.round(SIZE * interactiveScale)) : SIZE;
    const m = {
      mode: view.mode, width: w, height: w,
      azimuth: view.azimuth, elevation: view.elevation, zoom: view.zoom,
      light_azimuth: view.light_azimuth, light_elevation: view.light_elevation,
      emission: view.emission,
      format: interactive ? "jpeg" : "png", quality: interactive ? 70 : 90,
      samples_per_voxel: interactive ? 0.5 : 1.0,   // drag frames: half the samples (trame's "interactive quality")
      // orbiting reuses the cached illumination (no step); moving the light needs one
      steps: interactive && !lightDrag ? 0 : 1,
      interactive, seq: ++seq,
    };
    if (view.preset) m.preset = view.preset;
    return m;
  }

  // --- the socket ---------------------------------------------------------------
  function connect() {
    if (ws) { ws.onclose = null; ws.close(); }
    inFlight = false; meta = null;
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    const q = new URLSearchParams();
    if (apiKey) q.set("api_key", apiKey);
    if (pacsAuth) q.set("pacs_auth", pacsAuth);
    const qs = q.toString() ? "?" + q : "";
    ws = new WebSocket(`${proto}//${location.host}/volumes/${encodeURIComponent(view.volume)}/ws${qs}`);
    ws.binaryType = "blob";
    wsVolume = view.volume;
    ws.onopen = () => { setStatus("connected"); still(); };
    ws.onclose = (ev) => {
      setStatus(`connection closed${ev.reason ? ": " + ev.reason : ""}; reconnecting…`, true);
      if (ev.code !== 1008) setTimeout(() => { if (wsVolume === view.volume) connect(); }, 1000);
    };
    ws.onmessage = (ev) => {
      if (typeof ev.data === "string") {
        const msg = JSON.parse(ev.data);
        if (msg.type === "frame") meta = msg;
        else if (msg.type === "busy") $("busy").hidden = false;
        else if (msg.type === "error") { setStatus(msg.detail, true); inFlight = false; pump(); }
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

  // One frame in flight: the newest state goes out when the previous frame lands.
  let lightDragging = false;
  function interactive() { pendingInteractive = true; wantStill = false; unconverged(); pump(); }
  function still() { pendingInteractive = false; wantStill = true; setProgress(0, 1, false, true); pump(); }
  function pump() {
    if (inFlight) return;
    if (pendingInteractive) { pendingInteractive = false; send(message(true, lightDragging)); }
    else if (wantStill) { wantStill = false; send(message(false)); }
  }
  function unconverged() {
    img.dataset.converged = "false";
    $("progress").dataset.converged = "false";
  }

  function showFrame(blob, m) {
    const u = URL.createObjectURL(blob);
    img.onload = () => { if (lastUrl) URL.revokeObjectURL(lastUrl); lastUrl = u; };
    img.src = u;
    frameCount++;
    $("busy").hidden = true;
    img.dataset.frames = String(frameCount);
    if (m.interactive) {
      // keep drag frames under ~70 ms: adapt their resolution
      const t = (m.timings && m.timings.total) || 0;
      if (t > 70) interactiveScale = Math.max(0.15, interactiveScale * 0.85);
      else if (t < 30) interactiveScale = Math.min(0.75, interactiveScale * 1.1);
      inFlight = false;
    } else {
      setProgress(m.step, m.total, m.converged);
      inFlight = !m.converged;   // the server keeps refining this still frame
      if (pendingInteractive || wantStill) inFlight = false;
    }
    showTimings(m);
    pump();
  }

  function setProgress(step, total, converged, restart = false) {
    const pct = converged ? 100 : total > 0 ? Math.min(99, Math.floor(100 * step / total)) : 0;
    $("progress").value = restart ? 0 : pct;
    $("progress-text").textContent = restart ? "refining…" :
      converged ? "100% converged" : `${pct}% (${step}/${total})`;
    img.dataset.converged = String(!!converged && !restart);
    $("progress").dataset.converged = img.dataset.converged;
  }

  function showTimings(m) {
    const rows = Object.entries(m.timings || {}).map(
      ([k, v]) => `<tr><td>${k}</td><td>${v.toFixed(1)}</td></tr>`).join("");
    $("timings").tBodies[0].innerHTML = rows;
    $("frame-info").textContent = `${m.width}×${m.height} ${m.format || ""} · ${((m.bytes || 0) / 1024).toFixed(0)} KiB` +
      (m.interactive ? " · drag frame" : ` · step ${m.step}/${m.total}`);
    $("camera-text").textContent =
      `az ${view.azimuth.toFixed(0)}° · el ${view.elevation.toFixed(0)}° · zoom ${view.zoom.toFixed(2)}`;
  }

  // --- interaction ---------------------------------------------------------------
  let drag = null;
  stage.addEventListener("pointerdown", (e) => {
    stage.setPointerCapture(e.pointerId);
    lightDragging = e.shiftKey;
    drag = { x: e.clientX, y: e.clientY, light: e.shiftKey };
    stage.classList.add(e.shiftKey ? "light" : "dragging");
  });
  stage.addEventListener("pointermove", (e) => {
    if (!drag) return;
    const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    drag.x = e.clientX; drag.y = e.clientY;
    if (drag.light) {
      view.light_azimuth = wrap(view.light_azimuth + dx * 0.5);
      view.light_elevation = clamp(view.light_elevation - dy * 0.5, -89, 89);
      syncLightInputs();
    } else {
      view.azimuth = wrap(view.azimuth - dx * 0.4);
      view.elevation = clamp(view.elevation + dy * 0.4, -89, 89);
    }
    interactive();
  });
  const endDrag = () => {
    if (!drag) return;
    drag = null; lightDragging = false;
    stage.classList.remove("dragging", "light");
    still();
  };
  stage.addEventListener("pointerup", endDrag);
  stage.addEventListener("pointercancel", endDrag);
  let wheelTimer = null;
  stage.addEventListener("wheel", (e) => {
    e.preventDefault();
    view.zoom = clamp(view.zoom * Math.exp(-e.deltaY * 0.001), 0.2, 20);
    interactive();
    clearTimeout(wheelTimer);
    wheelTimer = setTimeout(still, 200);
  }, { passive: false });
  stage.addEventListener("dblclick", () => { Object.assign(view, initial); still(); });
  $("reset").addEventListener("click", () => { Object.assign(view, initial); still(); });

  function wrap(a) { return ((a + 180) % 360 + 360) % 360 - 180; }
  function clamp(v, lo, hi) { return Math.min(hi, Math.max(lo, v)); }
  function syncLightInputs() {
    $("light-az").value = view.light_azimuth; $("light-el").value = view.light_elevation;
    $("light-az-out").textContent = view.light_azimuth.toFixed(0) + "°";
    $("light-el-out").textContent = view.light_elevation.toFixed(0) + "°";
  }
  for (const id of ["light-az", "light-el"]) {
    const input = $(id);
    input.addEventListener("input", () => {
      view.light_azimuth = +$("light-az").value; view.light_elevation = +$("light-el").value;
      syncLightInputs(); lightDragging = true; interactive();
    });
    input.addEventListener("change", () => { lightDragging = false; still(); });
  }
  $("mode").addEventListener("change", () => { view.mode = $("mode").value; still(); });
  $("preset").addEventListener("change", () => { view.preset = $("preset").value; still(); });
  $("emission").addEventListener("change", () => { view.emission = $("emission").checked; still(); });
  $("volume").addEventListener("change", () => { view.volume = $("volume").value; connect(); });

  $("file").addEventListener("change", async () => {
    const f = $("file").files[0];
    if (!f) return;
    const form = new FormData();
    form.append("file", f);
    $("upload-label").textContent = "Uploading…";
    setStatus(`uploading ${(f.size / 1048576).toFixed(1)} MiB…`);
    try {
      const rec = await (await api("volumes", { method: "POST", body: form })).json();
      await loadVolumes(rec.id);
      view.volume = rec.id; $("volume").value = rec.id; connect();
      setStatus(`uploaded: ${rec.shape.join("×")} ${rec.modality}`);
    } catch (err) {
      setStatus("upload failed: " + err.message, true);
    } finally {
      $("upload-label").textContent = "Upload…"; $("file").value = "";
    }
  });

  async function loadVolumes(select) {
    const vols = await (await api("volumes")).json();
    const sel = $("volume");
    sel.innerHTML = "";
    for (const v of vols) {
      const o = document.createElement("option");
      o.value = v.id;
      o.textContent = `${v.name} (${v.modality}, ${v.shape.join("×")})`;
      sel.appendChild(o);
    }
    if (!vols.some((v) => v.id === view.volume) && vols.length) view.volume = vols[0].id;
    sel.value = select || view.volume;
  }

  // Show a volume that is not in the list (those of passthrough PACS sources are not listed).
  async function openVolume(id, rec) {
    await loadVolumes(id);
    const sel = $("volume");
    if (![...sel.options].some((o) => o.value === id)) {
      const o = document.createElement("option");
      o.value = id;
      o.textContent = rec ? `${rec.name} (${rec.modality}, ${rec.shape.join("×")})` : id;
      sel.appendChild(o);
    }
    sel.value = id;
    view.volume = id;
    unconverged();
    connect();
  }
  // For pacs.js (the PACS panel and launches from a radiology viewer).
  window.voxlightViewer = {
    api, openVolume, setStatus,
    setPacsAuth(v) { pacsAuth = v || ""; if (pacsAuth) sessionStorage.setItem("voxlight_pacs_auth", pacsAuth); else sessionStorage.removeItem("voxlight_pacs_auth"); },
    pacsAuth: () => pacsAuth,
  };

  async function loadPresets() {
    const presets = await (await api("presets")).json();
    for (const p of presets) {
      const o = document.createElement("option");
      o.value = o.textContent = p.name;
      $("preset").appendChild(o);
    }
    $("preset").value = view.preset;
  }

  async function loadModes() {
    const modes = await (await api("modes")).json();
    for (const m of modes) {
      const o = document.createElement("option");
      o.value = m.name;
      o.textContent = m.label;
      o.title = m.description;
      $("mode").appendChild(o);
    }
    if (!modes.some((m) => m.name === view.mode) && modes.length) view.mode = modes[0].name;
    $("mode").value = view.mode;
  }

  async function loadFormats() {   // what an upload may be: GET /formats
    const formats = (await (await api("formats")).json()).filter((f) => !f.needs_zip);
    // a browser matches the last extension only: ".nii.gz" is offered as ".gz"
    $("file").accept = [...new Set(formats.map((f) => "." + f.suffix.split(".").pop()))].join(",");
    $("file").parentElement.title = "a single " + formats.map((f) => f.suffix).join(", ") +
      " file (a .zip for a DICOM series or a header with its data file)";
  }

  syncLightInputs();
  // /?source=&study=&series= (a launch from a radiology viewer): pacs.js opens that series instead.
  const launching = params.get("source") && params.get("study") && params.get("series");
  // pacs.js opens a series once the lists (GET /volumes, /presets, /modes, /formats) are in place
  window.voxlightViewer.ready = Promise.all([loadVolumes(), loadPresets(), loadModes(), loadFormats()]);
  window.voxlightViewer.ready
    .then(() => { if (!launching) connect(); })
    .catch((err) => setStatus(err.message, true));
})();
