// Talking to the piano-serve HTTP API: upload with ?async=true, poll the status URL, fetch the result.
// The API base defaults to the page's own origin; `?api=http://host:port` points the page at another
// service (which must allow this origin through its CORS allow-list).

export function apiBase() {
  const fromQuery = new URLSearchParams(window.location.search).get("api");
  return (fromQuery || window.location.origin).replace(/\/+$/, "");
}

export function absolute(url) {
  return new URL(url, apiBase() + "/").toString();
}

function headers(apiKey) {
  return apiKey ? { Authorization: `Bearer ${apiKey}` } : {};
}

async function errorMessage(response) {
  try {
    const body = await response.json();
    return `${body.error || response.status}: ${typeof body.detail === "string" ? body.detail : JSON.stringify(body.detail)}`;
  } catch {
    return `HTTP ${response.status}`;
  }
}

export function kindOf(file) {
  const name = file.name.toLowerCase();
  if (/\.(jpe?g|png)$/.test(name)) return "rgb";
  if (/\.(nii|nii\.gz|zip|dcm)$/.test(name)) return "mri";
  return null;
}

/** Upload a file and wait for the result; `onProgress(fraction, stage)` is called while it runs. */
export async function runInference(file, { side = "auto", apiKey = "", onProgress = () => {} } = {}) {
  const kind = kindOf(file);
  if (!kind) throw new Error("Unsupported file type: use .nii, .nii.gz, .zip (DICOM), .jpg or .png");
  const form = new FormData();
  form.append("file", file, file.name);
  const params = new URLSearchParams({ async: "true" });
  if (kind === "mri") params.set("side", side);
  onProgress(0.02, "uploading");
  const response = await fetch(`${apiBase()}/v1/${kind}?${params}`, { method: "POST", body: form, headers: headers(apiKey) });
  if (!response.ok && response.status !== 202) throw new Error(await errorMessage(response));
  let doc = await response.json();
  while (doc.status && doc.status !== "done") {
    if (doc.status === "failed") {
      const e = doc.error || {};
      throw new Error(`${e.error || "failed"}: ${e.detail || "inference failed"}`);
    }
    onProgress(Math.max(0.05, doc.progress || 0), doc.stage || doc.status);
    await new Promise((resolve) => setTimeout(resolve, 400));
    const poll = await fetch(absolute(doc.status_url), { headers: headers(apiKey) });
    if (!poll.ok && poll.status !== 202) throw new Error(await errorMessage(poll));
    doc = await poll.json();
  }
  onProgress(1, "done");
  return { kind, doc };
}

export async function fetchBytes(url, apiKey = "") {
  const response = await fetch(absolute(url), { headers: headers(apiKey) });
  if (!response.ok) throw new Error(await errorMessage(response));
  return new Uint8Array(await response.arrayBuffer());
}

/** POST a refit of hand ``hand`` of result ``id`` (``joints``: name -> mm; ``rejectFingers``); the new result. */
export async function refitResult(id, { hand = 0, joints = {}, rejectFingers = [] }, apiKey = "") {
  const response = await fetch(`${apiBase()}/v1/results/${id}/refit`, {
    method: "POST",
    headers: { ...headers(apiKey), "Content-Type": "application/json" },
    body: JSON.stringify({ hand, joints, reject_fingers: rejectFingers }),
  });
  if (!response.ok) throw new Error(await errorMessage(response));
  return response.json();
}
