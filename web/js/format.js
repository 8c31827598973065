// Small helpers shared by the pages: building elements without HTML strings (so no text from
// the server is ever parsed as markup), times in the browser's zone, durations and sizes.

/** `el("td", {class: "x"}, "text", child)`: an element with attributes and children. */
export function el(tag, attributes = {}, ...children) {
  const node = document.createElement(tag);
  for (const [key, value] of Object.entries(attributes)) {
    if (value === undefined || value === null || value === false) continue;
    if (key.startsWith("on") && typeof value === "function") node.addEventListener(key.slice(2), value);
    else if (key === "text") node.textContent = value;
    else node.setAttribute(key, value === true ? "" : String(value));
  }
  for (const child of children.flat()) {
    if (child === undefined || child === null || child === false) continue;
    node.append(child instanceof Node ? child : document.createTextNode(String(child)));
  }
  return node;
}

const timeFormat = new Intl.DateTimeFormat(undefined, {
  dateStyle: "medium",
  timeStyle: "medium",
});

/** An instant as the browser's zone shows it, with the zone's name in the tooltip. */
export function time(iso) {
  if (!iso) return el("span", { class: "muted" }, "—");
  const date = new Date(iso);
  return el(
    "time",
    { datetime: iso, title: Intl.DateTimeFormat().resolvedOptions().timeZone },
    timeFormat.format(date),
  );
}

/** Seconds between two instants (the second defaults to now), as `1 min 5 s`. */
export function duration(fromIso, toIso) {
  if (!fromIso) return "—";
  const ms = (toIso ? new Date(toIso) : new Date()) - new Date(fromIso);
  return seconds(Math.max(0, ms / 1000));
}

export function seconds(s) {
  if (s < 10) return `${s.toFixed(1)} s`;
  if (s < 60) return `${Math.round(s)} s`;
  const m = Math.floor(s / 60);
  if (m < 60) return `${m} min ${Math.round(s - m * 60)} s`;
  const h = Math.floor(m / 60);
  return `${h} h ${m - h * 60} min`;
}

export function bytes(n) {
  const units = ["B", "KiB", "MiB", "GiB", "TiB"];
  let value = n;
  let unit = 0;
  while (value >= 1024 && unit < units.length - 1) {
    value /= 1024;
    unit += 1;
  }
  return unit === 0 ? `${n} B` : `${value.toFixed(1)} ${units[unit]}`;
}

export function percent(fraction) {
  return `${Math.round((fraction || 0) * 100)} %`;
}

/** A progress bar with its value for assistive technology. */
export function progressBar(fraction, label) {
  return el("progress", { max: "1", value: String(fraction || 0), "aria-label": label });
}

/** A state badge (`queued`, `running`, ...). */
export function stateBadge(state) {
  return el("span", { class: `state state-${state}`, "data-state": state }, state);
}

/** The last 8 characters of an id (ids are UUID v7: their start is the creation time, alike
 * for jobs made together), the whole in the tooltip. */
export function shortId(id) {
  return el("code", { title: id }, id.slice(-8));
}

/** Every string under a `warnings` key of `value`, however deep. */
export function collectWarnings(value, out) {
  if (!value || typeof value !== "object") return;
  if (Array.isArray(value)) {
    value.forEach((v) => collectWarnings(v, out));
    return;
  }
  for (const [key, v] of Object.entries(value)) {
    if (key === "warnings" && Array.isArray(v)) {
      for (const w of v) out.push(typeof w === "string" ? w : JSON.stringify(w));
    } else {
      collectWarnings(v, out);
    }
  }
}
