// Capture names for the pages that show a job's captures by id: read once per capture with
// GET /v1/captures/{id} and kept for the life of the page.

import { json } from "./api.js";
import { el } from "./format.js";

const cache = new Map();

/** The capture's record (cached), or null if it cannot be read. */
export function capture(id) {
  if (!cache.has(id)) cache.set(id, json(`/v1/captures/${id}`).catch(() => null));
  return cache.get(id);
}

/** Elements naming the captures (their names once known, their ids until then). */
export function captureNames(ids) {
  return (ids || []).map((id) => {
    const node = el("span", { class: "capture", title: id, "data-capture": id }, id.slice(-8));
    capture(id).then((c) => {
      if (c) node.textContent = c.name;
    });
    return node;
  });
}
