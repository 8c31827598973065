// A succeeded job's results: the report's pictures, the metrics table of every evaluation
// (each series: the method and every baseline), and each artifact with its size and
// SHA-256 to download. Files come through fetch with the bearer header and are shown or
// saved from blob: links (a plain link could not carry the token).

import { artifactPath, blob, json } from "./api.js";
import { bytes, collectWarnings, el } from "./format.js";
import { showReference } from "./reference.js";

const PICTURE = /^image\/(png|svg\+xml|jpeg)$/;
const MAX_PICTURES = 24;
const MAX_JSON_BYTES = 8 << 20;

export async function showResults(container, job, addWarnings) {
  let list;
  try {
    list = await json(`/v1/jobs/${job.id}/artifacts`);
  } catch (error) {
    container.append(el("p", { class: "error" }, `Could not list the results: ${error.message}`));
    return;
  }
  const artifacts = list.artifacts;
  const pictures = artifacts.filter((a) => PICTURE.test(a.content_type) || /\.(png|svg)$/.test(a.name));
  const metrics = artifacts.filter((a) => /(^|\/)metrics\.json$/.test(a.name) && a.size < MAX_JSON_BYTES);
  const diagnostics = artifacts.filter((a) => /(^|\/)diagnostics\.json$/.test(a.name) && a.size < MAX_JSON_BYTES);

  if (metrics.length) {
    const card = el("section", { class: "card", id: "job-metrics" }, el("h2", {}, "Metrics"));
    container.append(card);
    for (const a of metrics) {
      try {
        const data = JSON.parse(await (await blob(artifactPath(job.id, a.name))).text());
        card.append(metricsTable(a.name, data));
      } catch (error) {
        card.append(el("p", { class: "error" }, `${a.name}: ${error.message}`));
      }
    }
  }

  // Comparisons with a reference ground scan: their own cards (reference.js).
  await showReference(container, job, artifacts);

  if (pictures.length) {
    const grid = el("div", { class: "pictures" });
    container.append(el("section", { class: "card", id: "job-pictures" }, el("h2", {}, "Pictures"), grid));
    for (const a of pictures.slice(0, MAX_PICTURES)) {
      const img = el("img", { alt: a.name, loading: "lazy" });
      grid.append(el("figure", {}, img, el("figcaption", {}, a.name)));
      blob(artifactPath(job.id, a.name))
        .then((b) => {
          img.src = URL.createObjectURL(b);
        })
        .catch(() => img.replaceWith(el("p", { class: "error" }, `${a.name} could not be read`)));
    }
    if (pictures.length > MAX_PICTURES) {
      grid.append(el("p", { class: "muted" }, `${pictures.length - MAX_PICTURES} more pictures in the files below.`));
    }
  }

  for (const a of diagnostics) {
    blob(artifactPath(job.id, a.name))
      .then((b) => b.text())
      .then((text) => {
        const found = [];
        collectWarnings(JSON.parse(text), found);
        addWarnings(found.map((w) => `${a.name}: ${w}`));
      })
      .catch(() => {});
  }

  const rows = artifacts.map((a) => {
    const status = el("span", { class: "muted" });
    const button = el(
      "button",
      {
        type: "button",
        "aria-label": `Download ${a.name}`,
        onclick: async () => {
          button.disabled = true;
          status.textContent = "downloading…";
          try {
            const url = URL.createObjectURL(await blob(artifactPath(job.id, a.name)));
            const link = el("a", { href: url, download: a.name.split("/").pop() }, "save again");
            status.replaceChildren(link);
            link.click();
          } catch (error) {
            status.textContent = `failed: ${error.message}`;
          } finally {
            button.disabled = false;
          }
        },
      },
      "Download",
    );
    return el(
      "tr",
      { "data-artifact": a.name },
      el("th", { scope: "row" }, a.name),
      el("td", { class: "num" }, bytes(a.size)),
      el("td", {}, el("code", { class: "sha", title: a.sha256 }, a.sha256)),
      el("td", {}, button, " ", status),
    );
  });
  container.append(
    el(
      "section",
      { class: "card", id: "job-artifacts" },
      el("h2", {}, "Files"),
      el(
        "table",
        { class: "artifacts" },
        el("thead", {}, el("tr", {}, ["Name", "Size", "SHA-256", ""].map((h) => el("th", { scope: "col" }, h)))),
        el("tbody", {}, rows),
      ),
    ),
  );
}

const fmt = (v, digits = 4) => (typeof v === "number" && Number.isFinite(v) ? v.toFixed(digits) : "—");

/** One evaluation's table: a row per series (the method, then every baseline). */
function metricsTable(name, data) {
  const series = Object.entries(data).filter(([, v]) => v && typeof v === "object" && "point_error_m" in v);
  series.sort(([a], [b]) => (a === "method" ? -1 : b === "method" ? 1 : a.localeCompare(b)));
  const table = el(
    "table",
    { class: "metrics", "data-metrics": name },
    el("caption", {}, name),
    el(
      "thead",
      {},
      el(
        "tr",
        {},
        ["Series", "Point error median (m)", "p95 (m)", "RMSE (m)", "ATE (m)", "Rotation RMSE (°)", "Points"].map((h) => el("th", { scope: "col" }, h)),
      ),
    ),
    el(
      "tbody",
      {},
      series.map(([key, m]) =>
        el(
          "tr",
          { "data-series": key },
          el("th", { scope: "row" }, key),
          el("td", { class: "num" }, fmt(m.point_error_m?.median)),
          el("td", { class: "num" }, fmt(m.point_error_m?.p95)),
          el("td", { class: "num" }, fmt(m.point_error_m?.rmse)),
          el("td", { class: "num" }, fmt(m.ate_m)),
          el("td", { class: "num" }, fmt(m.rotation_rmse_deg, 3)),
          el("td", { class: "num" }, m.points ?? "—"),
        ),
      ),
    ),
  );
  const parts = [table];
  const failures = Object.entries(data.baseline_failures || {});
  if (failures.length) {
    parts.push(el("ul", { class: "muted" }, failures.map(([k, why]) => el("li", {}, `${k} could not run: ${why}`))));
  }
  if (data.reference) parts.push(el("p", { class: "muted" }, "Against the reference scan: see its card below."));
  else if (!series.length) parts.push(el("p", { class: "muted" }, "No series in this file."));
  return el("div", { class: "metrics-block" }, parts);
}
