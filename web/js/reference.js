// The comparison with a reference ground scan (the paper's Fig. 8 without the truth): for an
// evaluate job's metrics.json, and each of a survey's evaluation/<aerial>/<static>/metrics.json,
// the registration's verdict (trusted, or refused with its reason in plain words), its overlap
// and residual, the share of points compared, the figures of every series (the method and
// each baseline) beside the truth's where the capture had one, the overlaid histogram of the
// distances (SVG) and the pictures of the clouds coloured by distance. Everything comes from
// the job's artifacts, read through fetch with the bearer header.

import { artifactPath, blob } from "./api.js";
import { el, percent } from "./format.js";

const MAX_JSON_BYTES = 8 << 20;
const HISTOGRAM = "reference_distance_histogram.svg";
const MAP_PREFIX = "reference_distance_map_";

/** Why a registration was refused, in plain words (the verdict's `reason`). */
const REFUSALS = {
  not_registered: "the two scans could not be registered at all: no common surfaces were found",
  too_little_overlap: "too little of the two scans agrees after registration: they may show different parts of the site",
  residual_too_large: "the surfaces that agree still lie too far apart for the fit to be trusted",
  degenerate: "the surfaces the scans share leave a direction free (one wall, a flat floor), so the fit could slide along it",
};

/** Adds a card per reference comparison among `artifacts` to `container`. */
export async function showReference(container, job, artifacts) {
  const byName = new Map(artifacts.map((a) => [a.name, a]));
  const candidates = artifacts.filter((a) => /(^|\/)metrics\.json$/.test(a.name) && a.size < MAX_JSON_BYTES);
  for (const a of candidates) {
    let data;
    try {
      data = JSON.parse(await (await blob(artifactPath(job.id, a.name))).text());
    } catch {
      continue;
    }
    if (!data || typeof data !== "object" || !data.reference) continue;
    const folder = a.name.slice(0, a.name.length - "metrics.json".length);
    container.append(referenceCard(job, folder, data, byName));
  }
}

const mm = (metres, digits = 1) => (typeof metres === "number" && Number.isFinite(metres) ? (metres * 1e3).toFixed(digits) : "—");

function referenceCard(job, folder, data, byName) {
  const r = data.reference;
  const g = r.registration || {};
  const trusted = g.verdict === "trusted";
  const card = el("section", {
    class: "card reference",
    "data-reference": folder || "/",
    "aria-label": `Against the reference ${r.reference}`,
  });
  card.append(el("h2", {}, `Against the reference ground scan ${r.reference}`));
  if (folder) card.append(el("p", { class: "muted" }, `Files under ${folder}`));
  const verdict = trusted
    ? el("p", { class: "verdict verdict-trusted", "data-verdict": "trusted" }, "Registration trusted: the figures below measure the rectified cloud against the ground scan.")
    : el(
        "p",
        { class: "verdict verdict-refused", "data-verdict": "refused", role: "alert" },
        `No comparison: the registration onto the reference is not trusted, because ${REFUSALS[g.reason] || "it did not pass its checks"}.`,
        g.detail ? el("span", { class: "muted" }, ` (${g.detail})`) : null,
      );
  card.append(verdict);
  card.append(registrationFacts(g));
  if (!trusted) return card;
  card.append(seriesTable(data));
  const pictures = el("div", { class: "pictures" });
  const histogram = byName.get(`${folder}${HISTOGRAM}`);
  if (histogram) pictures.append(picture(job, histogram, "Distances to the reference's surface, every series on the same bins", "reference-histogram"));
  for (const name of seriesOrder(r.series)) {
    const map = byName.get(`${folder}${MAP_PREFIX}${name}.png`);
    if (map) pictures.append(picture(job, map, `${name}: red in front of the reference's surface, blue behind, green on it, grey not compared`, "reference-map"));
  }
  if (pictures.childElementCount) card.append(pictures);
  return card;
}

function registrationFacts(g) {
  const facts = [
    ["Direction", (g.direction || "—").replaceAll("_", " ")],
    ["Inliers", g.inliers ?? "—"],
    ["Overlap", `${percent(g.overlap_cloud)} of the rectified cloud, ${percent(g.overlap_reference)} of the reference`],
    ["Residual (RMS)", `${mm(g.rmse_m)} mm`],
    ["Constraint (translation / rotation)", `${fmt(g.translation_constraint, 3)} / ${fmt(g.rotation_constraint, 3)}`],
  ];
  const dl = el("dl", { class: "facts", id: "reference-registration" });
  for (const [k, v] of facts) dl.append(el("dt", {}, k), el("dd", {}, String(v)));
  for (const note of g.notes || []) dl.append(el("dt", {}, "Note"), el("dd", {}, note));
  return dl;
}

const fmt = (v, digits) => (typeof v === "number" && Number.isFinite(v) ? v.toFixed(digits) : "—");

function seriesOrder(series) {
  return Object.keys(series || {}).sort((a, b) => (a === "method" ? -1 : b === "method" ? 1 : a.localeCompare(b)));
}

/** A row per series: its truth beside the reference-based figures. */
function seriesTable(data) {
  const series = data.reference.series || {};
  const truthOf = (name) => (name === "method" ? data.method : data[name] || data.baselines?.[name]);
  const hasTruth = seriesOrder(series).some((n) => truthOf(n)?.point_error_m);
  const headers = [
    "Series",
    ...(hasTruth ? ["Truth median (mm)", "Truth p95 (mm)"] : []),
    "3D estimate (mm)",
    "Surface median (mm)",
    "Surface p95 (mm)",
    "Signed mean (mm)",
    "M3C2 median (mm)",
    "Points compared",
  ];
  const rows = seriesOrder(series).map((name) => {
    const s = series[name];
    const truth = truthOf(name)?.point_error_m;
    const cells = [
      ...(hasTruth ? [mm(truth?.median), mm(truth?.p95)] : []),
      s.paired?.error_3d_median_m == null ? "beyond reach" : mm(s.paired.error_3d_median_m),
      mm(s.distance_m?.median),
      mm(s.distance_m?.p95),
      mm(s.signed_mean_m),
      mm(s.m3c2?.distance_m?.median),
      `${percent(s.share_compared)} of ${s.points}`,
    ];
    return el("tr", { "data-series": name }, el("th", { scope: "row" }, name), cells.map((c) => el("td", { class: "num" }, c)));
  });
  return el(
    "div",
    { class: "metrics-block" },
    el(
      "table",
      { class: "metrics", id: "reference-series" },
      el("caption", {}, "Each series against the reference (the 3D estimate on the method's patches; surface distances on each series' own compared points)"),
      el("thead", {}, el("tr", {}, headers.map((h) => el("th", { scope: "col" }, h)))),
      el("tbody", {}, rows),
    ),
  );
}

function picture(job, artifact, caption, role) {
  const img = el("img", { alt: caption, loading: "lazy", "data-role": role });
  blob(artifactPath(job.id, artifact.name))
    .then((b) => {
      img.src = URL.createObjectURL(b);
    })
    .catch(() => img.replaceWith(el("p", { class: "error" }, `${artifact.name} could not be read`)));
  return el("figure", {}, img, el("figcaption", {}, caption));
}
