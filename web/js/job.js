// A job's page: state, stage and progress (live, from the project's event stream), the stage
// timeline with durations, warnings, the error and its reason, the log (following live),
// cancel and retry where the role allows, a survey's children, and once it succeeded its
// results (results.js).

import { ApiError, json } from "./api.js";
import * as events from "./events.js";
import { captureNames } from "./captures.js";
import { collectWarnings, duration, el, percent, progressBar, shortId, stateBadge, time } from "./format.js";
import { showResults } from "./results.js";
import { addViewerLink } from "./viewer.js";
import { session } from "./session.js";

const TERMINAL = new Set(["succeeded", "failed", "cancelled"]);

export function showJob(view, id) {
  let job = null;
  let logOffset = 0;
  let logReading = false;
  let resultsShown = false;
  let closed = false;

  const head = el("section", { class: "card", id: "job-head", "aria-live": "polite" });
  const controls = el("div", { class: "controls", id: "job-controls" });
  const message = el("p", { class: "error", role: "alert", id: "job-message" });
  const failure = el("section", { class: "card failure", id: "job-error", hidden: true });
  const stages = el("tbody", { id: "job-stages" });
  const warnings = el("ul", { id: "job-warnings" });
  const warningsCard = el("section", { class: "card", hidden: true }, el("h2", {}, "Warnings"), warnings);
  const children = el("tbody", { id: "job-children" });
  const childrenCard = el(
    "section",
    { class: "card", hidden: true },
    el("h2", {}, "Child jobs"),
    el("table", {}, el("thead", {}, el("tr", {}, ["Job", "Kind", "Captures", "State", "Stage", "Progress"].map((h) => el("th", { scope: "col" }, h)))), children),
  );
  const log = el("pre", { class: "log", id: "job-log", tabindex: "0", "aria-label": "Job log" });
  const follow = el("input", { type: "checkbox", id: "log-follow", checked: true });
  const viewerLink = el("div", { id: "job-viewer-link" });
  const results = el("div", { id: "job-results" });

  view.append(
    el("p", {}, el("a", { href: "#/jobs" }, "← All jobs")),
    head,
    controls,
    message,
    failure,
    el(
      "section",
      { class: "card" },
      el("h2", {}, "Stages"),
      el("table", { class: "stages" }, el("thead", {}, el("tr", {}, ["Stage", "Progress", "Started", "Duration", "Checkpointed"].map((h) => el("th", { scope: "col" }, h)))), stages),
    ),
    warningsCard,
    childrenCard,
    viewerLink,
    results,
    el(
      "section",
      { class: "card" },
      el("h2", {}, "Log"),
      el("label", { for: "log-follow", class: "inline" }, follow, " follow the end"),
      log,
    ),
  );

  function render() {
    head.replaceChildren(
      el("h1", {}, `${job.kind} job `, shortId(job.id)),
      el(
        "dl",
        { class: "facts" },
        el("dt", {}, "State"), el("dd", { id: "job-state", "data-state": job.state }, stateBadge(job.state), job.cancel_requested && !TERMINAL.has(job.state) ? " (cancel requested)" : ""),
        el("dt", {}, "Stage"), el("dd", { id: "job-stage" }, job.stage || "—"),
        el("dt", {}, "Progress"), el("dd", {}, progressBar(job.progress, "Job progress"), " ", el("span", { id: "job-progress" }, percent(job.progress))),
        el("dt", {}, "Captures"), el("dd", {}, captureNames(job.captures)),
        job.parent_id ? [el("dt", {}, "Part of"), el("dd", {}, el("a", { href: `#/jobs/${job.parent_id}` }, shortId(job.parent_id)))] : null,
        el("dt", {}, "Attempts"), el("dd", {}, `${job.attempts} of ${job.max_attempts}`),
        el("dt", {}, "Created"), el("dd", {}, time(job.created_at)),
        el("dt", {}, "Started"), el("dd", {}, time(job.started_at)),
        el("dt", {}, "Finished"), el("dd", {}, time(job.finished_at)),
        el("dt", {}, "Took"), el("dd", {}, job.started_at ? duration(job.started_at, job.finished_at) : "—"),
      ),
    );
    // Rebuilt only when the set of controls changes, so keyboard focus stays put.
    const wanted = [
      session.canWrite && !TERMINAL.has(job.state) && !job.cancel_requested ? "cancel" : null,
      session.canWrite && (job.state === "failed" || job.state === "cancelled") ? "retry" : null,
    ].filter(Boolean);
    if (controls.dataset.shown !== wanted.join(",")) {
      controls.dataset.shown = wanted.join(",");
      controls.replaceChildren(
        ...wanted.map((action) =>
          el(
            "button",
            { type: "button", id: `job-${action}`, onclick: () => act(action) },
            action === "cancel" ? "Cancel job" : "Retry job",
          ),
        ),
      );
    }
    if (job.last_error && job.state !== "succeeded") {
      failure.hidden = false;
      failure.replaceChildren(
        el("h2", {}, job.state === "failed" ? "Why it failed" : "Last error"),
        el("p", { id: "job-error-message" }, job.last_error.message),
        el("p", { class: "muted" }, "Code ", el("code", {}, job.last_error.code), job.last_error.retryable ? " (retryable)" : ""),
      );
    } else {
      failure.hidden = true;
    }
    stages.replaceChildren(
      ...(job.stages || []).map((s) =>
        el(
          "tr",
          { "data-stage": s.name },
          el("th", { scope: "row" }, s.name),
          el("td", {}, progressBar(s.progress, `Progress of stage ${s.name}`), " ", percent(s.progress)),
          el("td", {}, time(s.started_at)),
          el("td", {}, duration(s.started_at, s.finished_at || (TERMINAL.has(job.state) ? job.finished_at : null))),
          el("td", {}, s.checkpointed ? "yes" : "no"),
        ),
      ),
    );
    const found = [];
    collectWarnings(job.result, found);
    setWarnings(found);
    if (job.state === "succeeded" && !resultsShown) {
      resultsShown = true;
      addViewerLink(viewerLink, job);
      showResults(results, job, setWarnings);
    }
  }

  const allWarnings = new Set();
  function setWarnings(list) {
    for (const w of list) allWarnings.add(w);
    warnings.replaceChildren(...[...allWarnings].map((w) => el("li", {}, w)));
    warningsCard.hidden = allWarnings.size === 0;
  }

  async function act(action) {
    message.textContent = "";
    try {
      job = await json(`/v1/jobs/${id}/${action}`, { method: "POST" });
      render();
    } catch (error) {
      message.textContent = error instanceof ApiError ? error.lines().join(" ") : error.message;
    }
  }

  async function readLog() {
    if (logReading || closed) return;
    logReading = true;
    try {
      for (;;) {
        const chunk = await json(`/v1/jobs/${id}/log?offset=${logOffset}&limit=1000`);
        if (closed) return;
        if (chunk.lines.length) {
          log.append(chunk.lines.map((l) => `${new Date(l.at).toLocaleTimeString()}  ${l.line}\n`).join(""));
          if (follow.checked) log.scrollTop = log.scrollHeight;
        }
        const moved = chunk.next_offset !== logOffset;
        logOffset = chunk.next_offset;
        if (!moved || !job || logOffset >= job.log_lines) break;
      }
    } catch {
      // The next event reads on.
    } finally {
      logReading = false;
    }
  }

  const childRows = new Map();
  function childRow(child) {
    let tr = childRows.get(child.id);
    if (!tr) {
      tr = el("tr", { "data-job": child.id });
      childRows.set(child.id, tr);
      children.append(tr);
    }
    tr.dataset.state = child.state;
    tr.replaceChildren(
      el("td", {}, el("a", { href: `#/jobs/${child.id}` }, shortId(child.id))),
      el("td", {}, child.kind),
      el("td", {}, captureNames(child.captures)),
      el("td", {}, stateBadge(child.state)),
      el("td", {}, child.stage || "—"),
      el("td", {}, progressBar(child.progress, `Progress of job ${child.id.slice(-8)}`), " ", percent(child.progress)),
    );
    childrenCard.hidden = false;
  }

  async function load() {
    try {
      job = await json(`/v1/jobs/${id}`);
    } catch (error) {
      head.replaceChildren(el("h1", {}, "Job not found"), el("p", {}, error.message));
      return;
    }
    if (closed) return;
    render();
    readLog();
    try {
      const list = await json(`/v1/jobs?parent=${id}&limit=200`);
      list.jobs.forEach(childRow);
    } catch {
      // Children are shown as their events arrive.
    }
  }

  const offJob = events.onJob((changed) => {
    if (changed.id === id) {
      job = changed;
      render();
      if (changed.log_lines > logOffset) readLog();
    } else if (changed.parent_id === id) {
      childRow(changed);
    }
  });
  const offOpen = events.onOpen(load);
  load();
  // Durations of running stages move on between events.
  const timer = setInterval(() => {
    if (job && !TERMINAL.has(job.state)) render();
  }, 5000);
  return () => {
    closed = true;
    offJob();
    offOpen();
    clearInterval(timer);
  };
}
