// voxlight PACS panel: browse a configured DICOMweb source and render a series, and the launch URL
// /?source=NAME&study=UID&series=UID[&preset=&mode=] that a radiology viewer (OHIF) opens.
//
// Opening a series POSTs /dicomweb/{source}/studies/{study}/series/{series}; while the answer's
// state is "fetching" the panel polls GET /volumes/{id} and shows the instances done; once the first
// are in it opens the volume in the viewer (viewer.js), whose 3D frames are then the fetch's previews,
// labelled "preview · 6 of 8 instances", refining to the whole series when the fetch ends (the slices
// follow then).
"use strict";

(() => {
  const $ = (id) => document.getElementById(id);
  const V = window.voxlightViewer;
  const params = new URL(location.href).searchParams;
  const enc = encodeURIComponent;
  let sources = [];

  function status(text, error = false) {
    $("pacs-status").textContent = text;
    $("pacs-status").classList.toggle("error", error);
  }
  const sleep = (ms) => new Promise((r) => setTimeout(r, ms));
  const source = () => sources.find((s) => s.name === $("pacs-source").value);

  function syncAuthRow() {
    const s = source();
    $("pacs-auth-row").hidden = !(s && s.auth === "passthrough");
    $("pacs-auth").value = V.pacsAuth();
  }

  // A study's columns in the list: [data-col, label, its text from a QIDO study of GET
  // /dicomweb/{source}/studies]; a value the PACS did not send is an empty cell, never "?".
  const STUDY_COLUMNS = [
    ["date", "Date", (st) => studyDate(st.date)],
    ["patient_id", "Patient ID", (st) => st.patient_id || ""],
    ["patient_name", "Name", (st) => (st.patient_name || "").replaceAll("^", " ").trim()],
    ["accession", "Accession", (st) => st.accession || ""],
    ["description", "Description", (st) => st.description || ""],
    ["modalities", "Modalities", (st) => (st.modalities || []).join("/")],
  ];
  const studyDate = (d) => (/^\d{8}$/.test(d || "") ? `${d.slice(0, 4)}-${d.slice(4, 6)}-${d.slice(6)}` : d || "");

  // A list row: `cells` is its text, or [[data-col, label, text], ...] for columns.
  function item(cells, title, buttonText, onClick, cls = "") {
    const li = document.createElement("li");
    if (cls) li.className = cls;
    for (const [col, label, text] of typeof cells === "string" ? [[null, null, cells]] : cells) {
      const span = document.createElement("span");
      span.textContent = text;
      span.title = label ? `${label}: ${text}` : title || text;
      if (col) span.dataset.col = col;
      li.appendChild(span);
    }
    if (buttonText) {
      const b = document.createElement("button");
      b.type = "button";
      b.textContent = buttonText;
      b.disabled = !onClick;
      if (onClick) b.addEventListener("click", () => { for (const x of li.parentNode.children) x.classList.remove("selected"); li.classList.add("selected"); onClick(); });
      li.appendChild(b);
    }
    return li;
  }

  async function search() {
    const s = source();
    if (!s) return;
    const q = new URLSearchParams();
    if ($("pacs-patient-id").value.trim()) q.set("PatientID", $("pacs-patient-id").value.trim());
    if ($("pacs-patient-name").value.trim()) q.set("PatientName", $("pacs-patient-name").value.trim());
    if ($("pacs-date").value.trim()) q.set("StudyDate", $("pacs-date").value.trim());
    status("searching…");
    $("pacs-studies").innerHTML = ""; $("pacs-series").innerHTML = "";
    const studies = await (await V.api(`dicomweb/${enc(s.name)}/studies?${q}`)).json();
    for (const st of studies) {
      const cells = STUDY_COLUMNS.map(([col, label, value]) => [col, label, value(st)]);
      $("pacs-studies").appendChild(item(cells, null, "Series", () => showSeries(s.name, st.study).catch(fail)));
    }
    status(`${studies.length} stud${studies.length === 1 ? "y" : "ies"}`);
  }

  async function showSeries(src, study) {
    status("listing series…");
    const list = await (await V.api(`dicomweb/${enc(src)}/studies/${enc(study)}/series`)).json();
    $("pacs-series").innerHTML = "";
    const rows = [];
    for (const se of list) {
      const text = `${se.number != null ? "#" + se.number + " " : ""}${se.modality || ""} ${se.description || ""} · ${se.instances ?? "?"} images`;
      const open = se.volume ? () => openSeries(src, study, se.series).catch(fail) : null;
      const li = item(text, se.reason || text, "Render", open, se.volume ? "" : "not-volume");
      $("pacs-series").appendChild(li);
      rows.push([li, se.series]);
    }
    status(`${list.length} series; ${list.filter((x) => x.volume).length} can be rendered`);
    thumbnails(src, study, rows);
  }

  // Each series' thumbnail, one at a time (the PACS's source gate is shared with searches), through
  // voxlight (GET .../thumbnail: the browser never talks to the PACS). A PACS without a rendered
  // endpoint answers 404: that row has no picture, and nothing is an error.
  async function thumbnails(src, study, rows) {
    for (const [li, series] of rows) {
      if (!li.isConnected) return;   // another study listed meanwhile
      try {
        const resp = await V.api(`dicomweb/${enc(src)}/studies/${enc(study)}/series/${enc(series)}/thumbnail`);
        const img = Object.assign(document.createElement("img"), { className: "thumb", alt: "" });
        img.src = URL.createObjectURL(await resp.blob());
        img.addEventListener("load", () => URL.revokeObjectURL(img.src), { once: true });
        li.prepend(img);
      } catch (_) { /* no thumbnail */ }
    }
  }

  async function openSeries(src, study, series) {
    document.body.dataset.pacsState = "fetching";
    status(`opening the series from ${src}…`);
    V.setStatus(`fetching from ${src}…`);
    const path = `dicomweb/${enc(src)}/studies/${enc(study)}/series/${enc(series)}?wait=0`;
    let rec = await (await V.api(path, { method: "POST" })).json();
    const fetchingId = rec.state === "fetching" ? rec.id : null;
    let opened = false;
    while (rec.state === "fetching") {
      const p = rec.progress || {};
      const text = `fetching from ${src}: ${p.instances_done || 0}/${p.instances_total || "?"} images, ` +
        `${((p.bytes || 0) / 1048576).toFixed(1)} MiB`;
      status(text); V.setStatus(text);
      if (!opened && p.instances_done > 0) {   // the first picture now: the frames of the instances in so far
        opened = true;
        document.body.dataset.pacsState = "preview";
        await V.ready;
        V.openVolume(rec.id, null, `series ${p.instances_total} images from ${src}`).catch(fail);
      }
      await sleep(250);
      rec = await (await V.api(`volumes/${enc(rec.id)}`)).json();
    }
    if (rec.state === "failed") throw new Error(`${rec.status}: ${rec.reason}`);
    document.body.dataset.pacsState = "ready";
    status(`${rec.name}: ${rec.shape.join("×")}`);
    await V.ready;   // the mode and preset lists (GET /modes, /presets) that a launch URL's mode= and preset= pick from
    await (opened ? V.volumeFetched(fetchingId, rec) : V.openVolume(rec.id, rec));
  }

  function fail(err) {
    document.body.dataset.pacsState = "failed";
    status(err.message, true);
    V.setStatus(err.message, true);
  }

  async function init() {
    try {
      sources = await (await V.api("dicomweb")).json();
    } catch (err) {
      sources = [];
    }
    if (sources.length) {
      $("pacs").hidden = false;
      for (const s of sources) {
        const o = document.createElement("option");
        o.value = o.textContent = s.name;
        $("pacs-source").appendChild(o);
      }
    }
    const launch = { source: params.get("source"), study: params.get("study"), series: params.get("series") };
    if (launch.source && sources.some((s) => s.name === launch.source)) $("pacs-source").value = launch.source;
    syncAuthRow();
    $("pacs-source").addEventListener("change", syncAuthRow);
    $("pacs-auth").addEventListener("change", () => V.setPacsAuth($("pacs-auth").value.trim()));
    $("pacs-search").addEventListener("submit", (e) => { e.preventDefault(); search().catch(fail); });
    if (launch.source && launch.study && launch.series) {
      await openSeries(launch.source, launch.study, launch.series).catch(fail);
    }
  }

  init();
})();
