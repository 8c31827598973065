// The jobs list: kind, captures, state, stage and progress of the project's jobs, newest
// first, kept up to date by the project's event stream without reloading. Filters by state,
// kind, capture and creation date are the API's (GET /v1/jobs query), and so is paging.

import { json } from "./api.js";
import * as events from "./events.js";
import { captureNames } from "./captures.js";
import { el, percent, progressBar, shortId, stateBadge, time } from "./format.js";

const STATES = ["queued", "running", "succeeded", "failed", "cancelled"];
const KINDS = ["validate", "rectify", "calibrate", "align", "evaluate", "survey"];
const PAGE = 25;

/** Filters kept while the tab lives, so coming back from a job keeps them. */
const filters = { state: "", kind: "", capture: "", from: "", to: "" };

export function showJobs(view) {
  const cursors = [null];
  let page = 0;
  let shown = new Map();
  let next = null;

  const select = (id, label, values, key) =>
    el(
      "label",
      { for: id },
      label,
      el(
        "select",
        {
          id,
          onchange: (e) => {
            filters[key] = e.target.value;
            reset();
          },
        },
        el("option", { value: "" }, "any"),
        values.map((v) => el("option", { value: v, selected: filters[key] === v }, v)),
      ),
    );
  const input = (id, label, type, key, extra = {}) =>
    el(
      "label",
      { for: id },
      label,
      el("input", {
        id,
        type,
        value: filters[key],
        ...extra,
        onchange: (e) => {
          filters[key] = e.target.value.trim();
          reset();
        },
      }),
    );

  const body = el("tbody", { id: "jobs-body" });
  const status = el("p", { class: "muted", id: "jobs-status", role: "status" });
  const newer = el("button", { type: "button", id: "jobs-newer", onclick: () => go(page - 1) }, "Newer");
  const older = el("button", { type: "button", id: "jobs-older", onclick: () => go(page + 1) }, "Older");
  view.append(
    el("h1", {}, "Jobs"),
    el(
      "form",
      { class: "filters", "aria-label": "Filter jobs", onsubmit: (e) => e.preventDefault() },
      select("filter-state", "State", STATES, "state"),
      select("filter-kind", "Kind", KINDS, "kind"),
      input("filter-capture", "Capture id", "text", "capture", {
        placeholder: "any",
        size: 12,
        pattern: "[0-9a-fA-F-]{36}",
      }),
      input("filter-from", "Created from", "date", "from"),
      input("filter-to", "to", "date", "to"),
    ),
    el(
      "table",
      { class: "jobs" },
      el("caption", { class: "sr-only" }, "Jobs of the project, newest first"),
      el(
        "thead",
        {},
        el(
          "tr",
          {},
          ["Job", "Kind", "Captures", "State", "Stage", "Progress", "Created"].map((h) =>
            el("th", { scope: "col" }, h),
          ),
        ),
      ),
      body,
    ),
    status,
    el("div", { class: "pager" }, newer, older),
  );

  function query(cursor) {
    const q = new URLSearchParams({ limit: String(PAGE) });
    if (filters.state) q.set("state", filters.state);
    if (filters.kind) q.set("kind", filters.kind);
    if (filters.capture) q.set("capture", filters.capture);
    // Dates are the browser's days: from its midnight to the next.
    if (filters.from) q.set("created_after", new Date(`${filters.from}T00:00:00`).toISOString());
    if (filters.to) {
      const end = new Date(`${filters.to}T00:00:00`);
      end.setDate(end.getDate() + 1);
      q.set("created_before", end.toISOString());
    }
    if (cursor) q.set("cursor", cursor);
    return `/v1/jobs?${q}`;
  }

  let loading = 0;
  async function load() {
    const ticket = ++loading;
    status.textContent = "Loading…";
    try {
      const list = await json(query(cursors[page]));
      if (ticket !== loading) return;
      next = list.next_cursor || null;
      shown = new Map();
      body.replaceChildren(...list.jobs.map((job) => row(job)));
      status.textContent = list.jobs.length ? "" : "No jobs match.";
    } catch (error) {
      if (ticket === loading) status.textContent = `Could not list jobs: ${error.message}`;
    }
    newer.disabled = page === 0;
    older.disabled = !next;
  }

  function go(to) {
    if (to < 0) return;
    if (to > page) {
      if (!next) return;
      cursors[to] = next;
    }
    page = to;
    load();
  }

  function reset() {
    cursors.length = 1;
    page = 0;
    load();
  }

  function row(job) {
    const tr = el("tr", { "data-job": job.id, "data-state": job.state });
    fill(tr, job);
    shown.set(job.id, { tr, updated: Date.parse(job.updated_at) });
    return tr;
  }

  function fill(tr, job) {
    tr.dataset.state = job.state;
    tr.replaceChildren(
      el("td", {}, el("a", { href: `#/jobs/${job.id}`, "aria-label": `Job ${job.id}` }, shortId(job.id))),
      el("td", { class: "kind" }, job.kind),
      el("td", {}, captureNames(job.captures)),
      el("td", { class: "state-cell" }, stateBadge(job.state)),
      el("td", { class: "stage" }, job.stage || "—"),
      el(
        "td",
        { class: "progress" },
        progressBar(job.progress, `Progress of job ${job.id.slice(-8)}`),
        " ",
        percent(job.progress),
      ),
      el("td", {}, time(job.created_at)),
    );
  }

  function matches(job) {
    if (filters.state && job.state !== filters.state) return false;
    if (filters.kind && job.kind !== filters.kind) return false;
    if (filters.capture && !(job.captures || []).includes(filters.capture.toLowerCase())) return false;
    const created = new Date(job.created_at);
    if (filters.from && created < new Date(`${filters.from}T00:00:00`)) return false;
    if (filters.to) {
      const end = new Date(`${filters.to}T00:00:00`);
      end.setDate(end.getDate() + 1);
      if (created >= end) return false;
    }
    return true;
  }

  const offJob = events.onJob((job) => {
    const known = shown.get(job.id);
    if (known) {
      const updated = Date.parse(job.updated_at);
      if (updated < known.updated) return;
      known.updated = updated;
      if (matches(job)) fill(known.tr, job);
      else {
        known.tr.remove();
        shown.delete(job.id);
      }
    } else if (page === 0 && matches(job)) {
      // A new job (or one that now matches the filters) goes on top of the first page.
      body.prepend(row(job));
      status.textContent = "";
    }
  });
  // Re-read the page whenever the stream (re)opens: nothing between two streams is lost.
  const offOpen = events.onOpen(load);
  load();
  return () => {
    offJob();
    offOpen();
  };
}
