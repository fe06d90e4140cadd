// The piano-serve web page: pick or drop an input, run it through the async API with progress, then show
// the bones in 3D, the slices with labels (MRI) or the overlay (photo), and offer the downloads.
import { absolute, fetchBytes, kindOf, refitResult, runInference } from "./api.js";
import { BONES, FINGERS, fingerOf } from "./bones.js";
import { readNifti } from "./nifti.js";
import { BoneView } from "./scene.js";
import { SliceView } from "./slices.js";

const $ = (id) => document.getElementById(id);
const status = $("status");
const progress = $("progress");

function setProgress(fraction, text, isError = false) {
  const pct = Math.round(fraction * 100);
  progress.setAttribute("aria-valuenow", String(pct));
  progress.querySelector(".fill").style.width = `${pct}%`;
  status.textContent = text;
  status.classList.toggle("error", isError);
}

const view = new BoneView($("canvas3d"), {
  tooltip: $("tooltip"),
  labelLayer: $("joint-labels"),
  onPick: (mm) => slices.setCursorWorld(mm),
  onJointMoved: (name, mm) => refit({ joints: { [name]: mm } }, `${name} moved`),
});

// A person's corrections: a dragged joint, or a finger that sits on the wrong evidence. The service fits the
// hand again to the same evidence and answers a new result (the old one stays); the page shows it.
let lastDrop = null;
async function refit(corrections, what) {
  if (!current) return;
  const index = Number($("hand-pick").value || 0);
  lastDrop = corrections.joints ? { ...corrections.joints } : null;
  try {
    setProgress(0.5, `Refitting (${what}) …`);
    const doc = await refitResult(current.doc.id, { hand: index, ...corrections }, current.apiKey);
    current = { ...current, doc };
    buildPicker(doc);
    await showHand(0);
    document.body.dataset.result = doc.id;
    setProgress(1, `Refit done (${what}): result ${doc.id}, from ${doc.refit_of.id}`);
  } catch (err) {
    setProgress(0, `Error: ${err.message}`, true);
    if (current) await showHand(index); // put the dragged marker back where the fit has it
  }
}
$("edit-joints").addEventListener("change", (e) => view.setEditing(e.target.checked));
$("reject-finger").addEventListener("click", () => {
  const finger = $("reject-which").value;
  refit({ rejectFingers: [finger] }, `${finger} finger set aside`);
});
const slices = new SliceView([0, 1, 2].map((a) => $(`slice-${a}`)), [0, 1, 2].map((a) => $(`idx-${a}`)), {
  markers: [0, 1, 2].map((a) => $(`markers-${a}`)),
  onWindow: ({ level, width }) => { $("wl-readout").textContent = `level ${level.toFixed(1)} · width ${width.toFixed(1)}`; },
  onCursor: ({ ijk, world, label }) => {
    view.setCursorMm(world);
    const bone = label > 0 ? BONES[label - 1] : "background";
    $("cursor").textContent = `voxel (${ijk.join(", ")}) · world RAS (${world.map((v) => v.toFixed(1)).join(", ")}) mm · ${bone}`;
  },
});

$("reset").addEventListener("click", () => view.resetView());
$("show-joints").addEventListener("change", (e) => view.setJointsVisible(e.target.checked));
$("show-names").addEventListener("change", (e) => view.setNamesVisible(e.target.checked));
$("opacity").addEventListener("input", (e) => slices.setOpacity(Number(e.target.value) / 100));
$("wl-preset").addEventListener("change", (e) => slices.setPreset(e.target.value));

// MRI results list the fingers not to rely on (extras.fingers_uncertain: outside the field of view, or not
// sitting on the bone net's bones); the page says so beside the finger and in the summary.
function uncertainFingers(hand) {
  const list = hand.extras?.fingers_uncertain;
  return Array.isArray(list) ? list : null;
}

function buildToggles(bones, uncertain) {
  const box = $("bone-toggles");
  box.replaceChildren(Object.assign(document.createElement("legend"), { textContent: "Show bones" }));
  const byFinger = new Map();
  for (const bone of bones) {
    const f = fingerOf(bone.name);
    if (!byFinger.has(f)) byFinger.set(f, []);
    byFinger.get(f).push(bone);
  }
  for (const [finger, list] of [...byFinger].sort((a, b) => a[0] - b[0])) {
    const head = document.createElement("label");
    head.className = "finger";
    const all = Object.assign(document.createElement("input"), { type: "checkbox", checked: true });
    all.dataset.finger = String(finger);
    head.append(all, ` ${FINGERS[finger]}`);
    if (uncertain?.includes(FINGERS[finger])) {
      head.classList.add("uncertain");
      head.title = "the fit of this finger is uncertain: do not rely on it";
      head.append(" (uncertain)");
    }
    box.append(head);
    const boxes = list.map((bone) => {
      const label = document.createElement("label");
      const cb = Object.assign(document.createElement("input"), { type: "checkbox", checked: true });
      cb.dataset.bone = bone.name;
      cb.addEventListener("change", () => view.setBoneVisible(bone.name, cb.checked));
      const swatch = Object.assign(document.createElement("span"), { className: "swatch" });
      swatch.style.background = bone.color;
      label.append(cb, swatch, bone.name);
      box.append(label);
      return cb;
    });
    all.addEventListener("change", () => boxes.forEach((cb) => {
      cb.checked = all.checked;
      view.setBoneVisible(cb.dataset.bone, cb.checked);
    }));
  }
  box.disabled = false;
}

// How far to trust a result, from what it says about itself: "untrusted" (the MRI bone fit was not used, or
// every finger is uncertain), "caution" (some fingers uncertain, a shape outside its usual range, a low
// confidence, a photo fit's quality flag) or "trusted".
const BETA_USUAL = 1000; // |beta_k| beyond this: more than about 20 % from the mean hand (beta0 = 500 is 10 %)

// Photo hands carry extras.quality (piano.rgb.quality): flags raised on fits not to be trusted.
const QUALITY_FLAGS = {
  fingers_collapsed: "fingers collapsed: a finger is far shorter than a hand's (a fist, or a bad detection)",
  keypoints_inconsistent: "the detector's keypoints fit no PIANO hand well (bunched or misplaced fingers)",
  overlaps_hand: "overlaps another reported hand: a duplicate, or two hands merged into one",
};

function qualityFlags(hand) {
  const flags = hand.extras?.quality?.flags;
  return Array.isArray(flags) ? flags : null;
}

function trustOf(doc, hand) {
  const reasons = [];
  let level = 0;
  const raise = (to, why) => { level = Math.max(level, to); reasons.push(why); };
  const uncertain = uncertainFingers(hand);
  if (doc.kind === "mri" && hand.extras?.refinement === "joints") {
    raise(2, "the bone fit was not used: bones and joints are the encoder's rough estimate");
  }
  if (uncertain?.length === 5) raise(2, "every finger is uncertain");
  else if (uncertain?.length) raise(1, `fingers not to rely on: ${uncertain.join(", ")}`);
  const outside = (hand.beta || []).map((b, k) => [k, b]).filter(([, b]) => Math.abs(b) > BETA_USUAL);
  if (outside.length) {
    raise(1, `shape outside its usual range: ${outside.map(([k, b]) => `β${k} = ${Math.round(b)}`).join(", ")}`);
  }
  if (Number(hand.confidence) < 0.5) raise(1, `low confidence (${Number(hand.confidence).toFixed(2)})`);
  for (const flag of qualityFlags(hand) || []) raise(1, QUALITY_FLAGS[flag] || `fit quality: ${flag}`);
  return { state: ["trusted", "caution", "untrusted"][level], reasons };
}

function showTrust(doc, hand) {
  const { state, reasons } = trustOf(doc, hand);
  const box = $("trust");
  box.hidden = false;
  box.dataset.trust = state;
  const title = { trusted: "No warning signs in this result", caution: "Check before use",
    untrusted: "Do not rely on this fit" }[state];
  box.replaceChildren(Object.assign(document.createElement("strong"), { textContent: title }));
  if (reasons.length) {
    const list = document.createElement("ul");
    for (const why of reasons) list.append(Object.assign(document.createElement("li"), { textContent: why }));
    box.append(list);
  }
}

function showMeasurements(hand) {
  const m = hand.measurements;
  $("measurements").hidden = !m;
  if (!m) return;
  const row = (cells) => {
    const tr = document.createElement("tr");
    cells.forEach((c, i) => tr.append(Object.assign(document.createElement(i ? "td" : "th"), { textContent: c })));
    return tr;
  };
  $("bone-table").tBodies[0].replaceChildren(
    ...Object.entries(m.bone_lengths_mm || {}).map(([bone, mm]) => row([bone, mm.toFixed(1)])));
  $("angle-table").tBodies[0].replaceChildren(...Object.entries(m.joint_angles_deg || {}).map(
    ([joint, a]) => row([joint, a.flexion.toFixed(1), a.abduction.toFixed(1)])));
}

function showInfo(doc, hand) {
  const info = $("hand-info");
  info.replaceChildren();
  const rows = [
    ["hands found", String(doc.hands.length)],
    ["side", hand.side],
    ["confidence", Number(hand.confidence).toFixed(2)],
    ["frame", hand.frame],
    ["total time", `${Math.round(Object.values(doc.timings_ms || {}).reduce((a, b) => Math.max(a, b), 0))} ms`],
  ];
  const uncertain = uncertainFingers(hand);
  if (uncertain) rows.push(["uncertain fingers", uncertain.length ? uncertain.join(", ") : "none"]);
  const flags = qualityFlags(hand);
  if (flags) rows.push(["fit quality", flags.length ? flags.join(", ") : "no flags"]);
  for (const [k, v] of rows) info.append(Object.assign(document.createElement("dt"), { textContent: k }),
    Object.assign(document.createElement("dd"), { textContent: v }));
}

function setDownloads(doc, hand) {
  $("downloads").hidden = false;
  $("dl-glb").href = absolute(hand.mesh_url);
  $("dl-glb").setAttribute("download", `${doc.id}.glb`);
  const labels = $("dl-labels");
  labels.parentElement.hidden = !hand.labels_url;
  if (hand.labels_url) {
    labels.href = absolute(hand.labels_url);
    labels.textContent = hand.labels_url.split("?")[0].endsWith(".png") ? "Bone labels (PNG)" : "Label volume (NIfTI)";
  }
  for (const [id, url, name] of [["dl-seg-nrrd", hand.seg_nrrd_url, "seg.nrrd"], ["dl-seg", hand.seg_url, "seg.dcm"],
    ["dl-sr", hand.sr_url, "sr.dcm"]]) {
    $(id).parentElement.hidden = !url;
    if (url) {
      $(id).href = absolute(url);
      $(id).setAttribute("download", `${doc.id}.${name}`);
    }
  }
  $("dl-json").href = absolute(doc.result_url || `/v1/results/${doc.id}`);
  $("dl-json").setAttribute("download", `${doc.id}.json`);
}

async function showMri(file, doc, hand, bones, apiKey) {
  const volumeBytes = doc.input?.volume_url
    ? await fetchBytes(doc.input.volume_url, apiKey)
    : /\.nii(\.gz)?$/i.test(file.name) ? new Uint8Array(await file.arrayBuffer()) : null;
  if (!volumeBytes) throw new Error("the service did not return the input volume for display");
  const volume = await readNifti(volumeBytes);
  const labels = hand.labels_url ? await readNifti(await fetchBytes(hand.labels_url, apiKey)) : null;
  const colours = new Map(bones.map((b) => [BONES.indexOf(b.name) + 1, hexToRgb(b.color)]));
  $("mri-view").hidden = false;
  slices.show(volume, labels, colours);
}

function hexToRgb(hex) {
  const n = parseInt(hex.slice(1), 16);
  return [(n >> 16) & 255, (n >> 8) & 255, n & 255];
}

let current = null; // the result on show: {file, doc, kind, apiKey}

function buildPicker(doc) {
  const pick = $("hand-pick");
  pick.replaceChildren(...doc.hands.map((h, i) => Object.assign(document.createElement("option"), {
    value: String(i), textContent: `hand ${i + 1}: ${h.side}, confidence ${Number(h.confidence).toFixed(2)}`,
  })));
  $("hand-pick-row").hidden = doc.hands.length < 2;
}

$("hand-pick").addEventListener("change", async (e) => {
  try {
    await showHand(Number(e.target.value));
  } catch (err) {
    setProgress(0, `Error: ${err.message}`, true);
  }
});

/** Show hand ``index`` of the current result: its bones, trust, measurements, downloads and slices. */
async function showHand(index) {
  const { file, doc, kind, apiKey } = current;
  const hand = doc.hands[index];
  $("hand-pick").value = String(index);
  document.body.dataset.hand = "";
  setProgress(1, `Loading the bones of hand ${index + 1} …`);
  const bones = await view.load(await fetchBytes(hand.mesh_url, apiKey), hand.frame);
  buildToggles(bones, uncertainFingers(hand));
  showTrust(doc, hand);
  showInfo(doc, hand);
  showMeasurements(hand);
  setDownloads(doc, hand);
  $("slices-empty").hidden = true;
  if (kind === "mri") {
    await showMri(file, doc, hand, bones, apiKey);
  } else {
    const overlay = hand.overlay_url || doc.overlay_url || hand.preview_url;
    $("overlay").src = absolute(overlay);
    $("overlay-link").href = absolute(overlay);
    $("photo-view").hidden = false;
  }
  setProgress(1, `Hand ${index + 1} of ${doc.hands.length} · ${hand.side} · result ${doc.id}`);
  document.body.dataset.hand = String(index);
}

async function handle(file) {
  const apiKey = $("apikey").value.trim();
  $("mri-view").hidden = true;
  $("photo-view").hidden = true;
  $("trust").hidden = true;
  $("hand-pick-row").hidden = true;
  delete document.body.dataset.result;
  $("slices-empty").hidden = false;
  const kind = kindOf(file);
  if (!kind) {
    setProgress(0, `${file.name}: unsupported file type (use .nii, .nii.gz, .zip, .jpg, .png)`, true);
    return;
  }
  try {
    setProgress(0.01, `Uploading ${file.name} …`);
    const { doc } = await runInference(file, {
      side: $("side").value,
      apiKey,
      onProgress: (f, stage) => setProgress(f, `${stage} … ${Math.round(f * 100)}%`),
    });
    if (!doc.hands?.length) throw new Error("no hand found");
    current = { file, doc, kind, apiKey };
    buildPicker(doc);
    await showHand(0);
    setProgress(1, `Done: ${doc.hands.length} hand(s) · ${doc.hands[0].side} · result ${doc.id}`);
    document.body.dataset.result = doc.id;
  } catch (err) {
    setProgress(0, `Error: ${err.message}`, true);
  }
}

const drop = $("drop");
const picker = $("file");
drop.addEventListener("click", () => picker.click());
drop.addEventListener("keydown", (e) => {
  if (e.key === "Enter" || e.key === " ") { e.preventDefault(); picker.click(); }
});
picker.addEventListener("change", () => picker.files[0] && handle(picker.files[0]));
drop.addEventListener("dragover", (e) => { e.preventDefault(); drop.classList.add("over"); });
drop.addEventListener("dragleave", () => drop.classList.remove("over"));
drop.addEventListener("drop", (e) => {
  e.preventDefault();
  drop.classList.remove("over");
  if (e.dataTransfer.files[0]) handle(e.dataTransfer.files[0]);
});
$("key-form").addEventListener("submit", (e) => e.preventDefault());
// For tests and for people poking around in the console.
window.pianoViewer = { view, slices, lastDrop: () => lastDrop };
document.querySelectorAll("[data-api-link]").forEach((a) => { a.href = absolute(a.dataset.apiLink); });
