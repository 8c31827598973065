// Upload for field teams: drop a capture folder (or choose it, or an archive of it), upload
// every file with tus and its SHA-256 for the server to verify (resumable: a dropped
// connection retries from the server's offset, and
// a reloaded tab that is given the same files again resumes them, from the upload addresses
// tus-js-client keeps in local storage under a fingerprint of each file's path, size and
// date), create the capture, wait for the server's validation (its problems shown in plain
// words), then start a rectify job per capture or one survey of them all.

import { ApiError, json, token } from "./api.js";
import { bytes, el, percent, stateBadge } from "./format.js";
import { session } from "./session.js";

const CHUNK = 8 << 20;
const PARALLEL = 3;
const RETRY_DELAYS = [0, 1000, 2000, 4000, 8000, 15000, 30000, 30000, 60000];
/** Largest file whose SHA-256 the page sends for the server to verify (WebCrypto hashes a
 * whole buffer at once; bigger files are hashed by the server alone). */
const MAX_HASHED_BYTES = 512 << 20;

/** Captures made from this tab (ids), kept while the tab lives. */
const made = [];

export function showUpload(view) {
  if (!session.canWrite) {
    view.append(el("h1", {}, "Upload"), el("p", {}, "Your role can look, not upload: ask for an uploader token."));
    return () => {};
  }
  let closed = false;
  const uploads = new Set();

  const folderInput = el("input", { type: "file", id: "pick-folder", webkitdirectory: true, multiple: true, class: "sr-only" });
  const archiveInput = el("input", { type: "file", id: "pick-archive", accept: ".zip,.tar,application/zip,application/x-tar", class: "sr-only" });
  const kind = el(
    "select",
    { id: "capture-kind" },
    el("option", { value: "aerial" }, "aerial (to rectify)"),
    el("option", { value: "static" }, "static (a ground scan)"),
  );
  const name = el("input", { id: "capture-name", type: "text", placeholder: "from the folder's name", size: 24 });
  const drop = el(
    "div",
    { class: "drop", id: "drop", tabindex: "0", role: "button", "aria-label": "Drop a capture folder or archive here, or press Enter to choose a folder" },
    el("p", {}, "Drop a capture folder or a .zip/.tar of it here"),
    el(
      "p",
      {},
      el("label", { for: "pick-folder", class: "button" }, "Choose a folder"),
      " ",
      el("label", { for: "pick-archive", class: "button" }, "Choose an archive"),
    ),
    folderInput,
    archiveInput,
  );
  const files = el("tbody", { id: "upload-files" });
  const status = el("div", { id: "upload-status", role: "status", "aria-live": "polite" });
  const problems = el("div", { id: "capture-problems", role: "alert" });
  const chooser = el("section", { class: "card", id: "start-job" });

  view.append(
    el("h1", {}, "Upload a capture"),
    el(
      "section",
      { class: "card" },
      el("div", { class: "row" }, el("label", { for: "capture-kind" }, "Kind ", kind), el("label", { for: "capture-name" }, "Name ", name)),
      drop,
      el("table", { class: "files" }, el("thead", {}, el("tr", {}, ["File", "Size", "Progress"].map((h) => el("th", { scope: "col" }, h)))), files),
      status,
      problems,
    ),
    chooser,
  );

  drop.addEventListener("keydown", (e) => {
    if (e.key === "Enter" || e.key === " ") {
      e.preventDefault();
      folderInput.click();
    }
  });
  drop.addEventListener("dragover", (e) => {
    e.preventDefault();
    drop.classList.add("over");
  });
  drop.addEventListener("dragleave", () => drop.classList.remove("over"));
  drop.addEventListener("drop", async (e) => {
    e.preventDefault();
    drop.classList.remove("over");
    const entries = [...e.dataTransfer.items].map((i) => i.webkitGetAsEntry && i.webkitGetAsEntry()).filter(Boolean);
    if (entries.length === 1 && entries[0].isDirectory) {
      const list = await walk(entries[0], "");
      start(entries[0].name, list, false);
    } else if (e.dataTransfer.files.length === 1 && isArchive(e.dataTransfer.files[0].name)) {
      const f = e.dataTransfer.files[0];
      start(baseName(f.name), [{ path: f.name, file: f }], true);
    } else {
      status.textContent = "Drop one capture folder, or one .zip or .tar archive of it.";
    }
  });
  folderInput.addEventListener("change", () => {
    const picked = [...folderInput.files];
    if (!picked.length) return;
    const top = picked[0].webkitRelativePath.split("/")[0];
    const list = picked
      .map((f) => ({ path: f.webkitRelativePath.split("/").slice(1).join("/"), file: f }))
      .filter((f) => f.path && !f.path.split("/").some((part) => part.startsWith(".")));
    start(top, list, false);
  });
  archiveInput.addEventListener("change", () => {
    const f = archiveInput.files[0];
    if (f) start(baseName(f.name), [{ path: f.name, file: f }], true);
  });

  let busy = false;
  async function start(folderName, list, archive) {
    if (busy) return;
    if (!list.length) {
      status.textContent = "That folder holds no files.";
      return;
    }
    busy = true;
    problems.replaceChildren();
    const captureName = name.value.trim() || folderName;
    list.sort((a, b) => a.path.localeCompare(b.path));
    const rows = list.map((item) => {
      const bar = el("progress", { max: "1", value: "0", "aria-label": `Upload of ${item.path}` });
      const text = el("span", {}, "waiting");
      files.append(el("tr", { "data-file": item.path }, el("th", { scope: "row" }, item.path), el("td", { class: "num" }, bytes(item.file.size)), el("td", {}, bar, " ", text)));
      return { ...item, bar, text };
    });
    const total = list.reduce((n, f) => n + f.file.size, 0);
    status.textContent = `Uploading ${list.length} file(s), ${bytes(total)}…`;
    try {
      const ids = await pool(rows, PARALLEL, uploadOne);
      if (closed) return;
      status.textContent = "Uploaded; creating the capture…";
      const body = { name: captureName, kind: kind.value };
      if (archive) body.archive = ids[0];
      else body.files = rows.map((r, i) => ({ path: r.path, upload_id: ids[i] }));
      let capture = await json("/v1/captures", { method: "POST", body });
      capture = await settle(capture);
      if (closed) return;
      made.push(capture.id);
      if (capture.state === "invalid") {
        status.replaceChildren("The capture ", el("strong", {}, capture.name), " is ", stateBadge("invalid"), ": it cannot be processed.");
        showProblems(capture);
      } else {
        status.replaceChildren("The capture ", el("strong", {}, capture.name), " is ", stateBadge(capture.state), ".");
      }
      renderChooser();
    } catch (error) {
      if (closed) return;
      status.textContent = "";
      const lines = error instanceof ApiError ? error.lines() : [String(error.message || error)];
      problems.replaceChildren(el("h2", {}, "The upload was refused"), el("ul", {}, lines.map((l) => el("li", {}, l))));
    } finally {
      busy = false;
    }
  }

  async function uploadOne(row) {
    row.text.textContent = "checksumming…";
    const sha256 = await sha256Hex(row.file);
    return new Promise((resolve, reject) => {
      const endpoint = new URL("/v1/uploads", location.href).href;
      const upload = new window.tus.Upload(row.file, {
        endpoint,
        chunkSize: CHUNK,
        retryDelays: RETRY_DELAYS,
        headers: { Authorization: `Bearer ${token()}` },
        // With its SHA-256 the server refuses to complete a file that arrived otherwise.
        metadata: sha256 ? { filename: row.path, sha256 } : { filename: row.path },
        removeFingerprintOnSuccess: true,
        // The path inside the capture tells two frames of one size and date apart.
        fingerprint: (file) => Promise.resolve(["flyscan", endpoint, row.path, file.size, file.lastModified].join("|")),
        onProgress: (sent, size) => {
          row.bar.value = size ? sent / size : 1;
          row.text.textContent = percent(size ? sent / size : 1);
        },
        onShouldRetry: (error, attempt) => {
          row.text.textContent = `connection lost, retrying (${attempt + 1})…`;
          const status = error.originalResponse ? error.originalResponse.getStatus() : 0;
          return status === 0 || status === 409 || status === 423 || status >= 500;
        },
        onSuccess: () => {
          row.bar.value = 1;
          row.text.textContent = "done";
          uploads.delete(upload);
          resolve(upload.url.split("/").pop());
        },
        onError: (error) => {
          uploads.delete(upload);
          row.text.textContent = "failed";
          const response = error.originalResponse;
          let problem = null;
          try {
            problem = response ? JSON.parse(response.getBody()) : null;
          } catch {
            problem = null;
          }
          reject(problem ? new ApiError(response.getStatus(), problem) : error);
        },
      });
      uploads.add(upload);
      upload.findPreviousUploads().then((previous) => {
        if (previous.length) {
          row.text.textContent = "resuming…";
          upload.resumeFromPreviousUpload(previous[0]);
        }
        upload.start();
      });
    });
  }

  /** The file's SHA-256 (hex), or null where WebCrypto is missing (a page not served over
   * HTTPS or from localhost) or the file is too big to hash in memory. */
  async function sha256Hex(file) {
    if (!globalThis.crypto?.subtle || file.size > MAX_HASHED_BYTES) return null;
    const digest = new Uint8Array(await crypto.subtle.digest("SHA-256", await file.arrayBuffer()));
    return [...digest].map((b) => b.toString(16).padStart(2, "0")).join("");
  }

  /** Waits until an archive is unpacked and the capture validated (valid or invalid). */
  async function settle(capture) {
    while (!closed && (capture.state === "unpacking" || capture.state === "open")) {
      status.textContent = capture.state === "unpacking" ? "Unpacking the archive on the server…" : "Checking the capture's content…";
      await new Promise((r) => setTimeout(r, 1000));
      capture = await json(`/v1/captures/${capture.id}`);
    }
    return capture;
  }

  function showProblems(capture) {
    const items = [...(capture.problems || [])];
    for (const f of capture.files || []) for (const p of f.problems || []) items.push(`${f.path}: ${p}`);
    problems.replaceChildren(
      el("h2", {}, "What is wrong with it"),
      el("ul", { id: "capture-problem-list" }, (items.length ? items : ["The server found it invalid but gave no reason."]).map((p) => el("li", {}, p))),
    );
  }

  async function renderChooser() {
    let list = [];
    try {
      list = (await json("/v1/captures?limit=100")).captures.filter((c) => c.state === "valid");
    } catch (error) {
      chooser.replaceChildren(el("p", { class: "error" }, error.message));
      return;
    }
    if (closed) return;
    const boxes = list.map((c) =>
      el(
        "li",
        {},
        el("label", {}, el("input", { type: "checkbox", value: c.id, "data-kind": c.kind, checked: made.includes(c.id) }), ` ${c.name} (${c.kind}) `, el("code", { class: "muted" }, c.id.slice(-8))),
      ),
    );
    const jobKind = el("select", { id: "job-kind" }, el("option", { value: "rectify" }, "rectify each aerial capture"), el("option", { value: "survey" }, "survey: rectify, align and compare them all"));
    const result = el("p", { id: "start-result", role: "status" });
    const go = el("button", { type: "button", id: "start-job-button" }, "Start");
    go.addEventListener("click", async () => {
      const chosen = [...chooser.querySelectorAll("input[type=checkbox]:checked")];
      result.textContent = "";
      try {
        if (jobKind.value === "survey") {
          if (chosen.length < 2) throw new Error("a survey needs two captures or more");
          const job = await createJob("survey", chosen.map((c) => c.value));
          location.hash = `#/jobs/${job.id}`;
        } else {
          const aerial = chosen.filter((c) => c.dataset.kind === "aerial");
          if (!aerial.length) throw new Error("choose an aerial capture to rectify");
          const jobs = [];
          for (const c of aerial) jobs.push(await createJob("rectify", [c.value]));
          location.hash = jobs.length === 1 ? `#/jobs/${jobs[0].id}` : "#/jobs";
        }
      } catch (error) {
        result.textContent = error instanceof ApiError ? error.lines().join(" ") : error.message;
      }
    });
    chooser.replaceChildren(
      el("h2", {}, "Start a job"),
      list.length ? el("ul", { class: "choices" }, boxes) : el("p", { class: "muted" }, "No valid capture yet."),
      el("label", { for: "job-kind" }, "Job ", jobKind),
      " ",
      go,
      result,
    );
  }

  renderChooser();
  return () => {
    closed = true;
    for (const u of uploads) u.abort();
  };
}

function createJob(kind, captures) {
  return json("/v1/jobs", {
    method: "POST",
    body: { kind, captures, params: {} },
    headers: { "Idempotency-Key": crypto.randomUUID() },
  });
}

/** Runs `fn` over `items` with at most `n` at once; the results in order. */
async function pool(items, n, fn) {
  const results = new Array(items.length);
  let next = 0;
  async function worker() {
    while (next < items.length) {
      const i = next++;
      results[i] = await fn(items[i]);
    }
  }
  await Promise.all(Array.from({ length: Math.min(n, items.length) }, worker));
  return results;
}

/** The files under a dropped folder entry, with `/`-separated paths inside it (hidden
 * files and folders skipped). */
async function walk(dir, prefix) {
  const reader = dir.createReader();
  const children = [];
  for (;;) {
    const batch = await new Promise((resolve, reject) => reader.readEntries(resolve, reject));
    if (!batch.length) break;
    children.push(...batch);
  }
  const out = [];
  for (const child of children) {
    if (child.name.startsWith(".")) continue;
    if (child.isFile) {
      const file = await new Promise((resolve, reject) => child.file(resolve, reject));
      out.push({ path: prefix + child.name, file });
    } else if (child.isDirectory) {
      out.push(...(await walk(child, `${prefix}${child.name}/`)));
    }
  }
  return out;
}

function isArchive(filename) {
  return /\.(zip|tar)$/i.test(filename);
}

function baseName(filename) {
  return filename.replace(/\.(zip|tar)$/i, "");
}
