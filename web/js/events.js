// The project's live job changes: one `GET /v1/events` stream (Server-Sent Events) for the
// whole page. EventSource cannot send an Authorization header, so the stream is read with
// fetch and parsed here; it reconnects with a growing pause when the connection drops, and
// tells its listeners when it (re)opened so that they re-read what they show.

import { authHeaders } from "./api.js";

const jobListeners = new Set();
const openListeners = new Set();
const statusListeners = new Set();
let controller = null;
let running = false;

/** Calls `fn(job)` for every changed job; returns the unsubscribe function. */
export function onJob(fn) {
  jobListeners.add(fn);
  return () => jobListeners.delete(fn);
}

/** Calls `fn()` each time the stream (re)opens; returns the unsubscribe function. */
export function onOpen(fn) {
  openListeners.add(fn);
  return () => openListeners.delete(fn);
}

/** Calls `fn(status)` with "live", "connecting" or "offline". */
export function onStatus(fn) {
  statusListeners.add(fn);
  return () => statusListeners.delete(fn);
}

function setStatus(status) {
  for (const fn of statusListeners) fn(status);
}

/** Starts following the stream (once). */
export function start() {
  if (running) return;
  running = true;
  loop();
}

/** Stops following (sign out). */
export function stop() {
  running = false;
  if (controller) controller.abort();
  setStatus("offline");
}

async function loop() {
  let pause = 500;
  while (running) {
    setStatus("connecting");
    controller = new AbortController();
    try {
      const response = await fetch("/v1/events", {
        headers: authHeaders({ Accept: "text/event-stream" }),
        signal: controller.signal,
        cache: "no-store",
      });
      if (response.status === 401) {
        running = false;
        setStatus("offline");
        return;
      }
      if (!response.ok || !response.body) throw new Error(`HTTP ${response.status}`);
      setStatus("live");
      pause = 500;
      for (const fn of openListeners) fn();
      await read(response.body);
    } catch (error) {
      if (!running) return;
    }
    setStatus("connecting");
    await new Promise((resolve) => setTimeout(resolve, pause));
    pause = Math.min(pause * 2, 10000);
  }
}

/** Reads SSE frames (`event:`, `data:` lines, blank line ends one) until the body ends. */
async function read(body) {
  const reader = body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = "";
  let event = "message";
  let data = [];
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return;
    buffer += value;
    let end;
    while ((end = buffer.indexOf("\n")) >= 0) {
      let line = buffer.slice(0, end);
      buffer = buffer.slice(end + 1);
      if (line.endsWith("\r")) line = line.slice(0, -1);
      if (line === "") {
        if (data.length) dispatch(event, data.join("\n"));
        event = "message";
        data = [];
      } else if (line.startsWith(":")) {
        // A keep-alive comment.
      } else {
        const colon = line.indexOf(":");
        const field = colon < 0 ? line : line.slice(0, colon);
        let text = colon < 0 ? "" : line.slice(colon + 1);
        if (text.startsWith(" ")) text = text.slice(1);
        if (field === "event") event = text;
        else if (field === "data") data.push(text);
      }
    }
  }
}

function dispatch(event, data) {
  if (event !== "job") return;
  let job;
  try {
    job = JSON.parse(data);
  } catch {
    return;
  }
  for (const fn of jobListeners) fn(job);
}
