// voxlight viewer: the Segmentations panel (plain JS, no build step).
//
// Lists the open volume's segmentations (GET /volumes/{id}/segmentations), attaches one (POST with
// the label map and, optionally, its label table), and for the one picked shows its labels: a
// colour swatch (a colour picker), a visibility box and an opacity slider each, and whether the
// volume itself is drawn.  The frame's part is three render parameters (segmentation, labels,
// show_volume: voxlight/segmentation.py LabelView), which viewer.js adds to every frame it asks
// for and to the view's link.
"use strict";

window.VoxlightSegmentations = (panel, { api, note, changed, initial }) => {
  const $ = (sel) => panel.querySelector(sel);
  const pick = $("#seg-pick"), list = $("#seg-labels"), showVolume = $("#seg-volume"), file = $("#seg-file");
  let volume = null, records = [];
  let chosen = initial.segmentation || "";                 // the segmentation drawn ("" none)
  let styles = parseStyles(initial.labels || "");         // value -> {color, opacity, visible} the user set
  showVolume.checked = initial.show_volume !== "false";

  function parseStyles(text) {   // "5:#ff0000:0.5,7:off" -> {5: {...}, 7: {...}}
    const out = {};
    for (const item of text.split(",").filter(Boolean)) {
      const [v, what, opacity] = item.split(":");
      out[v] = what === "off" ? { visible: false } : what === "on" ? {} : { color: what, opacity: opacity ? +opacity : 1 };
    }
    return out;
  }
  function stylesText() {   // only what differs from a label's default: the request stays short
    const rec = records.find((r) => r.id === chosen);
    const parts = [];
    for (const lab of rec ? rec.labels : []) {
      const s = styles[lab.value];
      if (!s) continue;
      if (s.visible === false) parts.push(`${lab.value}:off`);
      else if ((s.color && s.color !== lab.color) || (s.opacity ?? 1) !== 1) {
        const opacity = s.opacity ?? 1;
        parts.push(`${lab.value}:${s.color || lab.color}${opacity !== 1 ? ":" + opacity : ""}`);
      }
    }
    return parts.join(",");
  }

  // --- what a frame asks for ---------------------------------------------------------------------
  function fields() {
    if (!chosen) return {};
    return { segmentation: chosen, labels: stylesText(), show_volume: showVolume.checked };
  }
  function link(q) {
    if (!chosen) return;
    q.set("segmentation", chosen);
    const text = stylesText();
    if (text) q.set("labels", text);
    if (!showVolume.checked) q.set("show_volume", "false");
  }

  // --- the list --------------------------------------------------------------------------------
  function drawPick() {
    pick.replaceChildren(new Option("none", ""));
    for (const r of records) pick.appendChild(new Option(`${r.name} (${r.labels.length} labels)`, r.id));
    pick.value = chosen;
  }
  function drawLabels() {
    list.replaceChildren();
    const rec = records.find((r) => r.id === chosen);
    panel.dataset.chosen = rec ? rec.id : "";
    showVolume.disabled = !rec;
    if (!rec) return;
    for (const lab of rec.labels) {
      const s = styles[lab.value] || {};
      const li = document.createElement("li");
      li.dataset.value = lab.value;
      li.title = `label ${lab.value}: ${lab.voxels} voxels`;
      const visible = Object.assign(document.createElement("input"), { type: "checkbox", checked: s.visible !== false });
      visible.className = "seg-visible";
      visible.setAttribute("aria-label", `show ${lab.name}`);
      const swatch = Object.assign(document.createElement("input"), { type: "color", value: s.color || lab.color });
      swatch.className = "seg-colour";
      swatch.setAttribute("aria-label", `colour of ${lab.name}`);
      const name = Object.assign(document.createElement("span"), { className: "seg-name", textContent: lab.name });
      const opacity = Object.assign(document.createElement("input"),
                                    { type: "range", min: 0, max: 1, step: 0.05, value: s.opacity ?? 1 });
      opacity.className = "seg-opacity";
      opacity.setAttribute("aria-label", `opacity of ${lab.name}`);
      const set = (change) => { styles[lab.value] = { ...styles[lab.value], ...change }; changed(); };
      visible.addEventListener("change", () => set({ visible: visible.checked }));
      swatch.addEventListener("change", () => set({ color: swatch.value, visible: true }));
      opacity.addEventListener("change", () => set({ opacity: +opacity.value }));
      li.append(visible, swatch, name, opacity);
      list.appendChild(li);
    }
  }

  // Another volume: the segmentation picked was the last volume's (a frame of this one asking for it
  // would be refused), so it goes before this volume's first frame is asked for.
  function forget(id) {
    if (volume !== null && volume !== id) { chosen = ""; styles = {}; }
    volume = id;
    records = [];
    drawPick(); drawLabels();
  }

  async function open(id) {   // a volume was opened: its segmentations (the link's pick kept once)
    forget(id);
    try {
      records = await (await api(`volumes/${encodeURIComponent(id)}/segmentations`)).json();
    } catch (err) {
      note(`segmentations of this volume: ${err.message}`, "error");
    }
    if (volume !== id) return;   // another volume was opened meanwhile
    if (!records.some((r) => r.id === chosen)) { chosen = ""; styles = {}; }
    drawPick(); drawLabels();
    if (chosen) changed();
  }

  pick.addEventListener("change", () => { chosen = pick.value; styles = {}; drawLabels(); changed(); });
  showVolume.addEventListener("change", changed);
  $("#seg-all").addEventListener("click", () => {   // all labels on, or all off when all are on
    const rec = records.find((r) => r.id === chosen);
    if (!rec) return;
    const on = rec.labels.some((lab) => (styles[lab.value] || {}).visible === false);
    for (const lab of rec.labels) styles[lab.value] = { ...styles[lab.value], visible: on };
    drawLabels(); changed();
  });
  file.addEventListener("change", async () => {
    const f = file.files[0];
    if (!f || !volume) return;
    const form = new FormData();
    form.append("file", f);
    note(`attaching the segmentation ${f.name}…`, "task");
    try {
      const rec = await (await api(`volumes/${encodeURIComponent(volume)}/segmentations`,
                                   { method: "POST", body: form })).json();
      records.push(rec);
      chosen = rec.id; styles = {};
      drawPick(); drawLabels(); changed();
      note(`attached ${rec.name}: ${rec.labels.length} labels`, "done");
    } catch (err) {
      note(`the segmentation ${f.name} was refused: ${err.message}`, "error");
    } finally {
      file.value = "";
    }
  });

  return { open, forget, fields, link };
};
