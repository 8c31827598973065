// The 3D viewer (#/view/<job id>): a job's raw, rectified, merged or evaluated cloud drawn with WebGL
// from its level-of-detail files (`viewer/<cloud>.lod.json`, the index, and `.lod.bin`, the
// nodes; pipeline/src/lod). The index is read once; then the nodes the camera sees are
// fetched by HTTP Range, coarse to fine by their size on screen, within a point budget, so a
// multi-million-point cloud shows at once and sharpens as nodes arrive. Every point lies in
// exactly one node, so the nodes drawn add up without repeats. Colours by RGB, intensity,
// time or per-point error (a mode the cloud lacks is greyed out); orbit, pan and zoom with
// mouse, wheel and touch (three.js OrbitControls); a click or tap on a point shows its
// coordinates in the cloud's frame.

import * as THREE from "/web/vendor/three-0.187.0/three.module.js";
import { OrbitControls } from "/web/vendor/three-0.187.0/OrbitControls.js";
import { artifactPath, blob, json, request } from "./api.js";
import { el, shortId } from "./format.js";

const CLOUDS = [
  ["rectified", "Rectified"],
  ["raw", "Raw"],
  ["merged", "Merged"],
  ["evaluated", "Evaluated"],
];
const MODES = [
  ["rgb", "RGB", "this cloud has no colour"],
  ["intensity", "Intensity", "this cloud has no intensity"],
  ["time", "Time", "this cloud has no point times"],
  ["error", "Error", "no per-point error: only an evaluation's cloud has one"],
];
const MODE_CODE = { rgb: 0, intensity: 1, time: 2, error: 3 };
const INDEX = /^viewer\/([a-z0-9_-]+)\.lod\.json$/;
/** Points drawn at most (the nodes chosen add up to no more). */
const POINT_BUDGET = 4_000_000;
/** Node fetches under way at once. */
const PARALLEL_LOADS = 6;
/** A node's children are fetched when its point spacing spans more pixels than this. */
const REFINE_PIXELS = 1.2;
const BACKGROUND = 0x10161d;

/** The clouds a job's artifacts offer for the viewer, by name (`rectified`, `raw`, ...). */
export function viewerClouds(artifacts) {
  const found = new Map();
  for (const a of artifacts) {
    const m = INDEX.exec(a.name);
    if (m) found.set(m[1], a.name);
  }
  return found;
}

/** Adds a "View in 3D" link to `container` when the job has viewer files. */
export async function addViewerLink(container, job) {
  try {
    const list = await json(`/v1/jobs/${job.id}/artifacts`);
    if (viewerClouds(list.artifacts).size === 0) return;
    container.append(
      el(
        "section",
        { class: "card", id: "job-viewer" },
        el("h2", {}, "3D view"),
        el("a", { class: "button", href: `#/view/${job.id}`, id: "view-3d" }, "View in 3D"),
        " ",
        el("span", { class: "muted" }, "the cloud in the browser"),
      ),
    );
  } catch {
    // No link: the files table still lists the clouds.
  }
}

const VERTEX = `
attribute float ptime;
attribute float perror;
attribute float pintensity;
attribute vec3 prgb;
uniform int mode;
uniform float pointSize;
varying vec3 vColor;
vec3 ramp(float t) {
  float s = clamp(t, 0.0, 1.0) * 4.0;
  vec3 a = vec3(0.20, 0.10, 0.55);
  vec3 b = vec3(0.12, 0.45, 0.85);
  vec3 c = vec3(0.18, 0.75, 0.45);
  vec3 d = vec3(0.96, 0.82, 0.18);
  vec3 e = vec3(0.86, 0.16, 0.10);
  if (s < 1.0) return mix(a, b, s);
  if (s < 2.0) return mix(b, c, s - 1.0);
  if (s < 3.0) return mix(c, d, s - 2.0);
  return mix(d, e, s - 3.0);
}
void main() {
  vec4 mv = modelViewMatrix * vec4(position, 1.0);
  gl_Position = projectionMatrix * mv;
  gl_PointSize = pointSize;
  if (mode == 0) vColor = prgb;
  else if (mode == 1) vColor = vec3(pow(pintensity, 0.7));
  else if (mode == 2) vColor = ramp(ptime);
  else vColor = ramp(perror);
}`;
const FRAGMENT = `
varying vec3 vColor;
void main() {
  vec2 d = gl_PointCoord - vec2(0.5);
  if (dot(d, d) > 0.25) discard;
  gl_FragColor = vec4(vColor, 1.0);
}`;

/** A max-heap of [priority, value]. */
class Heap {
  constructor() {
    this.items = [];
  }
  push(priority, value) {
    const a = this.items;
    a.push([priority, value]);
    let i = a.length - 1;
    while (i > 0) {
      const p = (i - 1) >> 1;
      if (a[p][0] >= a[i][0]) break;
      [a[p], a[i]] = [a[i], a[p]];
      i = p;
    }
  }
  pop() {
    const a = this.items;
    const top = a[0];
    const last = a.pop();
    if (a.length) {
      a[0] = last;
      let i = 0;
      for (;;) {
        const l = 2 * i + 1;
        const r = l + 1;
        let m = i;
        if (l < a.length && a[l][0] > a[m][0]) m = l;
        if (r < a.length && a[r][0] > a[m][0]) m = r;
        if (m === i) break;
        [a[m], a[i]] = [a[i], a[m]];
        i = m;
      }
    }
    return top;
  }
  get size() {
    return this.items.length;
  }
}

export function showViewer(view, jobId) {
  const abort = new AbortController();
  let closed = false;
  const status = el("span", { id: "viewer-status", role: "status", "aria-live": "polite", "data-state": "loading" }, "Loading…");
  const cloudChoice = el("fieldset", { class: "choice", id: "viewer-clouds" }, el("legend", {}, "Cloud"));
  const modeChoice = el("fieldset", { class: "choice", id: "viewer-modes" }, el("legend", {}, "Colour"));
  const size = el("input", { type: "range", id: "viewer-size", min: "1", max: "8", step: "0.5", value: "2" });
  const pickOut = el("p", { id: "viewer-pick", "aria-live": "polite" }, "Click or tap a point to see its coordinates.");
  const stage = el("div", { class: "viewer-stage", id: "viewer-stage" });
  const legend = el("p", { class: "muted", id: "viewer-legend" });
  view.append(
    el("p", {}, el("a", { href: `#/jobs/${jobId}` }, "← Job "), shortId(jobId)),
    el(
      "section",
      { class: "card viewer" },
      el("h1", {}, "3D view"),
      el(
        "div",
        { class: "viewer-bar" },
        cloudChoice,
        modeChoice,
        el("label", { for: "viewer-size" }, "Point size", size),
        status,
      ),
      stage,
      legend,
      pickOut,
      el("p", { class: "muted" }, "Drag to orbit, right-drag or two fingers to pan, wheel or pinch to zoom; arrow keys pan."),
    ),
  );

  // --- the scene ---------------------------------------------------------------------------
  let renderer;
  try {
    renderer = new THREE.WebGLRenderer({ antialias: false, preserveDrawingBuffer: true });
  } catch (error) {
    status.dataset.state = "failed";
    status.textContent = `This browser cannot draw WebGL: ${error.message}`;
    return () => {};
  }
  renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
  renderer.setClearColor(BACKGROUND, 1);
  const canvas = renderer.domElement;
  canvas.id = "viewer-canvas";
  canvas.tabIndex = 0;
  canvas.setAttribute("aria-label", "Point cloud; drag to orbit");
  stage.append(canvas);
  const scene = new THREE.Scene();
  const camera = new THREE.PerspectiveCamera(60, 1, 0.01, 1000);
  camera.up.set(0, 0, 1);
  const controls = new OrbitControls(camera, canvas);
  controls.enableDamping = false;
  controls.screenSpacePanning = true;
  controls.listenToKeyEvents(canvas);
  const material = new THREE.ShaderMaterial({
    vertexShader: VERTEX,
    fragmentShader: FRAGMENT,
    uniforms: { mode: { value: 0 }, pointSize: { value: 2 } },
  });
  const marker = new THREE.Points(
    new THREE.BufferGeometry().setAttribute("position", new THREE.Float32BufferAttribute([0, 0, 0], 3)),
    new THREE.PointsMaterial({ color: 0xff3da8, size: 12, sizeAttenuation: false, depthTest: false }),
  );
  marker.visible = false;
  marker.renderOrder = 1;
  scene.add(marker);

  let origin = null; // the first cloud's centre: positions are drawn relative to it (float32)
  let cloud = null; // {name, index, data, nodes, root}
  let mode = "rgb";
  const loaded = new Map(); // node id -> {node, points: THREE.Points, used}
  const loading = new Set();
  let wanted = [];
  let frame = 0;
  let needsSelect = true;
  let firstFrameAt = null;
  let stamp = 0;

  function resize() {
    const width = Math.max(stage.clientWidth, 100);
    const height = Math.max(Math.round(Math.min(window.innerHeight * 0.68, width * 0.7)), 240);
    renderer.setSize(width, height, true);
    camera.aspect = width / height;
    camera.updateProjectionMatrix();
    schedule(true);
  }
  const observer = new ResizeObserver(resize);
  observer.observe(stage);

  function schedule(select = false) {
    needsSelect = needsSelect || select;
    if (!frame && !closed) frame = requestAnimationFrame(draw);
  }

  function draw() {
    frame = 0;
    if (closed) return;
    if (needsSelect) {
      needsSelect = false;
      selectNodes();
    }
    renderer.render(scene, camera);
    let drawn = 0;
    for (const entry of loaded.values()) if (entry.points.visible) drawn += entry.node.points;
    status.dataset.points = String(drawn);
    if (drawn > 0 && firstFrameAt === null) {
      firstFrameAt = performance.now();
      status.dataset.firstFrameMs = String(Math.round(firstFrameAt));
    }
    const complete = cloud && loading.size === 0 && wanted.every((n) => loaded.has(n.id));
    if (complete) {
      if (status.dataset.state !== "complete") status.dataset.completeMs = String(Math.round(performance.now()));
      status.dataset.state = "complete";
      status.textContent = `${drawn.toLocaleString()} of ${cloud.index.points.toLocaleString()} points`;
    } else if (cloud) {
      status.dataset.state = "loading";
      status.textContent = `${drawn.toLocaleString()} points, loading…`;
    }
  }

  controls.addEventListener("change", () => schedule(true));

  // --- choosing and fetching nodes ----------------------------------------------------------
  const frustum = new THREE.Frustum();
  const matrix = new THREE.Matrix4();
  const box = new THREE.Box3();
  const centre = new THREE.Vector3();

  /** The nodes to draw: visible ones, largest on screen first, within the budget. */
  function selectNodes() {
    if (!cloud) return;
    camera.updateMatrixWorld();
    matrix.multiplyMatrices(camera.projectionMatrix, camera.matrixWorldInverse);
    frustum.setFromProjectionMatrix(matrix);
    const pixelsPerUnit = renderer.domElement.height / (2 * Math.tan((camera.fov * Math.PI) / 360));
    const heap = new Heap();
    heap.push(Infinity, cloud.root);
    const chosen = [];
    let budget = POINT_BUDGET;
    while (heap.size) {
      const [, node] = heap.pop();
      if (node.points > budget) continue;
      box.min.set(node.min[0] - origin[0], node.min[1] - origin[1], node.min[2] - origin[2]);
      box.max.set(box.min.x + node.size, box.min.y + node.size, box.min.z + node.size);
      if (!frustum.intersectsBox(box)) continue;
      chosen.push(node);
      budget -= node.points;
      box.getCenter(centre);
      const distance = Math.max(centre.distanceTo(camera.position) - node.size * 0.866, camera.near);
      const spacingPixels = (node.spacing / distance) * pixelsPerUnit;
      if (spacingPixels < REFINE_PIXELS) continue;
      for (const child of node.kids) {
        const d = Math.max(camera.position.distanceTo(centerOf(child)) - child.size * 0.866, camera.near);
        heap.push(child.size / d, child);
      }
    }
    wanted = chosen;
    const ids = new Set(chosen.map((n) => n.id));
    stamp += 1;
    for (const [id, entry] of loaded) {
      entry.points.visible = ids.has(id);
      if (entry.points.visible) entry.used = stamp;
    }
    evict(ids);
    pump();
  }

  const scratch = new THREE.Vector3();
  function centerOf(node) {
    const h = node.size / 2;
    return scratch.set(node.min[0] - origin[0] + h, node.min[1] - origin[1] + h, node.min[2] - origin[2] + h);
  }

  /** Drops the least recently drawn hidden nodes once they hold more than half the budget. */
  function evict(ids) {
    let hidden = 0;
    const candidates = [];
    for (const [id, entry] of loaded) {
      if (!ids.has(id)) {
        hidden += entry.node.points;
        candidates.push([entry.used, id]);
      }
    }
    candidates.sort((a, b) => a[0] - b[0]);
    for (const [, id] of candidates) {
      if (hidden <= POINT_BUDGET / 2) break;
      const entry = loaded.get(id);
      scene.remove(entry.points);
      entry.points.geometry.dispose();
      loaded.delete(id);
      hidden -= entry.node.points;
    }
  }

  /** Starts fetches of wanted nodes, in the order chosen (largest on screen first). */
  function pump() {
    for (const node of wanted) {
      if (loading.size >= PARALLEL_LOADS) break;
      if (loaded.has(node.id) || loading.has(node.id)) continue;
      loading.add(node.id);
      const current = cloud;
      fetchNode(current, node)
        .then((buffer) => {
          if (closed || current !== cloud) return;
          addNode(node, buffer);
        })
        .catch((error) => {
          if (closed || abort.signal.aborted) return;
          status.textContent = `A part of the cloud could not be read: ${error.message}`;
          node.failed = true;
        })
        .finally(() => {
          loading.delete(node.id);
          if (!closed && current === cloud) {
            if (!node.failed) pump();
            schedule();
          }
        });
    }
  }

  async function fetchNode(current, node) {
    const end = node.offset + node.length - 1;
    const response = await request(artifactPath(jobId, current.data), {
      headers: { Range: `bytes=${node.offset}-${end}` },
      signal: abort.signal,
    });
    const buffer = await response.arrayBuffer();
    if (response.status === 206 && buffer.byteLength === node.length) return buffer;
    if (response.status === 200 && buffer.byteLength >= node.offset + node.length) {
      return buffer.slice(node.offset, node.offset + node.length);
    }
    throw new Error(`node ${node.id}: ${buffer.byteLength} bytes, expected ${node.length}`);
  }

  function addNode(node, buffer) {
    const n = node.points;
    const a = cloud.index.attributes;
    const geometry = new THREE.BufferGeometry();
    const positions = new Uint16Array(buffer, 0, 3 * n);
    geometry.setAttribute("position", new THREE.BufferAttribute(positions, 3, true));
    let at = 6 * n;
    const arrays = { positions };
    if (a.time_s) {
      arrays.time = new Uint16Array(buffer, at, n);
      geometry.setAttribute("ptime", new THREE.BufferAttribute(arrays.time, 1, true));
      at += 2 * n;
    }
    if (a.error_m) {
      arrays.error = new Uint16Array(buffer, at, n);
      geometry.setAttribute("perror", new THREE.BufferAttribute(arrays.error, 1, true));
      at += 2 * n;
    }
    if (a.intensity) {
      arrays.intensity = new Uint8Array(buffer, at, n);
      geometry.setAttribute("pintensity", new THREE.BufferAttribute(arrays.intensity, 1, true));
      at += n;
    }
    if (a.rgb) {
      arrays.rgb = new Uint8Array(buffer, at, 3 * n);
      geometry.setAttribute("prgb", new THREE.BufferAttribute(arrays.rgb, 3, true));
    }
    const points = new THREE.Points(geometry, material);
    points.frustumCulled = false;
    points.position.set(node.min[0] - origin[0], node.min[1] - origin[1], node.min[2] - origin[2]);
    points.scale.setScalar(node.size);
    points.updateMatrixWorld();
    points.visible = wanted.includes(node);
    scene.add(points);
    loaded.set(node.id, { node, points, arrays, used: stamp });
  }

  // --- picking ------------------------------------------------------------------------------
  let down = null;
  canvas.addEventListener("pointerdown", (e) => {
    down = { x: e.clientX, y: e.clientY, at: performance.now() };
  });
  canvas.addEventListener("pointerup", (e) => {
    if (!down) return;
    const moved = Math.hypot(e.clientX - down.x, e.clientY - down.y);
    const quick = performance.now() - down.at < 600;
    down = null;
    if (moved < 5 && quick) pick(e.clientX, e.clientY);
  });

  const mvp = new THREE.Matrix4();
  /** The front-most drawn point within a few pixels of the client position. */
  function pick(clientX, clientY) {
    if (!cloud) return;
    const rect = canvas.getBoundingClientRect();
    const cx = clientX - rect.left;
    const cy = clientY - rect.top;
    const radius = Math.max(material.uniforms.pointSize.value, 4) + 2;
    const w = rect.width;
    const h = rect.height;
    camera.updateMatrixWorld();
    let best = null;
    for (const entry of loaded.values()) {
      if (!entry.points.visible) continue;
      mvp.multiplyMatrices(camera.projectionMatrix, camera.matrixWorldInverse).multiply(entry.points.matrixWorld);
      const m = mvp.elements;
      const q = entry.arrays.positions;
      for (let i = 0; i < entry.node.points; i += 1) {
        const x = q[3 * i] / 65535;
        const y = q[3 * i + 1] / 65535;
        const z = q[3 * i + 2] / 65535;
        const cw = m[3] * x + m[7] * y + m[11] * z + m[15];
        if (cw <= 0) continue;
        const px = ((m[0] * x + m[4] * y + m[8] * z + m[12]) / cw + 1) * 0.5 * w;
        const py = (1 - (m[1] * x + m[5] * y + m[9] * z + m[13]) / cw) * 0.5 * h;
        const dx = px - cx;
        const dy = py - cy;
        if (dx * dx + dy * dy > radius * radius) continue;
        if (!best || cw < best.depth) best = { entry, i, depth: cw };
      }
    }
    if (!best) {
      pickOut.textContent = "No point there: click or tap on a point.";
      delete pickOut.dataset.picked;
      marker.visible = false;
      schedule();
      return;
    }
    const { entry, i } = best;
    const node = entry.node;
    const q = entry.arrays.positions;
    const world = [0, 1, 2].map((k) => node.min[k] + (q[3 * i + k] / 65535) * node.size);
    const a = cloud.index.attributes;
    const facts = [`x ${world[0].toFixed(3)} m`, `y ${world[1].toFixed(3)} m`, `z ${world[2].toFixed(3)} m`];
    if (entry.arrays.intensity) facts.push(`intensity ${(entry.arrays.intensity[i] / 255).toFixed(2)}`);
    if (entry.arrays.time) {
      const [t0, t1] = a.time_s;
      facts.push(`time ${(t0 + (entry.arrays.time[i] / 65535) * (t1 - t0)).toFixed(3)} s`);
    }
    if (entry.arrays.error) {
      const [e0, e1] = a.error_m;
      facts.push(`error ${(e0 + (entry.arrays.error[i] / 65535) * (e1 - e0)).toFixed(3)} m`);
    }
    if (entry.arrays.rgb) facts.push(`RGB ${entry.arrays.rgb[3 * i]}, ${entry.arrays.rgb[3 * i + 1]}, ${entry.arrays.rgb[3 * i + 2]}`);
    pickOut.textContent = `Point in the ${cloud.name} cloud: ${facts.join(" · ")}`;
    pickOut.dataset.picked = JSON.stringify(world);
    marker.position.set(world[0] - origin[0], world[1] - origin[1], world[2] - origin[2]);
    marker.visible = true;
    schedule();
  }

  // --- clouds and colour modes --------------------------------------------------------------
  function clearCloud() {
    for (const entry of loaded.values()) {
      scene.remove(entry.points);
      entry.points.geometry.dispose();
    }
    loaded.clear();
    wanted = [];
    marker.visible = false;
  }

  async function openCloud(name, indexName) {
    status.dataset.state = "loading";
    status.textContent = `Opening the ${name} cloud…`;
    const index = JSON.parse(await (await blob(artifactPath(jobId, indexName))).text());
    if (closed) return;
    if (index.format !== "flyscan-lod-1") throw new Error(`unknown viewer format ${index.format}`);
    const dir = indexName.slice(0, indexName.lastIndexOf("/") + 1);
    const byKey = new Map();
    const nodes = index.nodes.map((n) => ({ ...n, id: `${n.level}-${n.x}-${n.y}-${n.z}`, kids: [] }));
    for (const n of nodes) byKey.set(n.id, n);
    for (const n of nodes) {
      if (n.level === 0) continue;
      const parent = byKey.get(`${n.level - 1}-${n.x >> 1}-${n.y >> 1}-${n.z >> 1}`);
      if (parent) parent.kids.push(n);
    }
    const root = byKey.get("0-0-0-0");
    if (!root) throw new Error("the index has no root node");
    clearCloud();
    const first = origin === null;
    if (first) {
      origin = [0, 1, 2].map((k) => (index.bounds_min[k] + index.bounds_max[k]) / 2);
    }
    cloud = { name, index, data: dir + index.data, root };
    for (const input of cloudChoice.querySelectorAll("input")) input.checked = input.value === name;
    updateModes();
    if (first) frame0(index);
    schedule(true);
  }

  /** Frames the camera on a cloud's bounding box, from above at an angle. */
  function frame0(index) {
    const extent = [0, 1, 2].map((k) => index.bounds_max[k] - index.bounds_min[k]);
    const radius = Math.max(Math.hypot(...extent) / 2, 0.5);
    camera.near = radius / 2000;
    camera.far = radius * 40;
    camera.position.set(radius * 0.9, -radius * 1.3, radius * 1.1);
    controls.target.set(0, 0, 0);
    camera.updateProjectionMatrix();
    controls.update();
  }

  function available(key) {
    const a = cloud?.index.attributes;
    if (!a) return false;
    return key === "rgb" ? a.rgb : key === "intensity" ? a.intensity : key === "time" ? !!a.time_s : !!a.error_m;
  }

  function updateModes() {
    if (!available(mode)) mode = MODES.map(([k]) => k).find(available) || "intensity";
    for (const input of modeChoice.querySelectorAll("input")) {
      const ok = available(input.value);
      input.disabled = !ok;
      input.checked = input.value === mode;
      input.parentElement.title = ok ? "" : MODES.find(([k]) => k === input.value)[2];
      input.parentElement.classList.toggle("unavailable", !ok);
    }
    material.uniforms.mode.value = MODE_CODE[mode];
    const a = cloud?.index.attributes;
    legend.textContent =
      mode === "time" && a?.time_s
        ? `Time: blue ${a.time_s[0].toFixed(2)} s → red ${a.time_s[1].toFixed(2)} s`
        : mode === "error" && a?.error_m
          ? a.error_m[0] < 0
            ? `Signed distance: blue ${a.error_m[0].toFixed(3)} m (behind) → red ${a.error_m[1].toFixed(3)} m (in front)`
            : `Error: blue 0 m → red ${a.error_m[1].toFixed(3)} m`
          : mode === "intensity"
            ? "Intensity: dark low → bright high"
            : "";
    schedule();
  }

  for (const [key, label, why] of MODES) {
    const input = el("input", { type: "radio", name: "viewer-mode", value: key, id: `viewer-mode-${key}` });
    input.addEventListener("change", () => {
      if (!input.checked) return;
      mode = key;
      updateModes();
    });
    modeChoice.append(el("label", { class: "inline", for: `viewer-mode-${key}`, title: why }, input, label));
  }
  size.addEventListener("input", () => {
    material.uniforms.pointSize.value = Number(size.value);
    schedule();
  });

  (async () => {
    try {
      const list = await json(`/v1/jobs/${jobId}/artifacts`);
      const clouds = viewerClouds(list.artifacts);
      if (clouds.size === 0) {
        status.dataset.state = "failed";
        status.textContent = "This job has no cloud to view (only rectify, align, evaluate and survey jobs publish one).";
        return;
      }
      for (const [key, label] of CLOUDS) {
        if (!clouds.has(key)) continue;
        const input = el("input", { type: "radio", name: "viewer-cloud", value: key, id: `viewer-cloud-${key}` });
        input.addEventListener("change", () => {
          if (!input.checked) return;
          openCloud(key, clouds.get(key)).catch(fail);
        });
        cloudChoice.append(el("label", { class: "inline", for: `viewer-cloud-${key}` }, input, label));
      }
      const start = CLOUDS.map(([k]) => k).find((k) => clouds.has(k)) || [...clouds.keys()][0];
      await openCloud(start, clouds.get(start));
    } catch (error) {
      fail(error);
    }
  })();

  function fail(error) {
    if (closed) return;
    status.dataset.state = "failed";
    status.textContent = `Could not open the cloud: ${error.message}`;
  }

  return () => {
    closed = true;
    abort.abort();
    if (frame) cancelAnimationFrame(frame);
    observer.disconnect();
    controls.dispose();
    clearCloud();
    material.dispose();
    renderer.dispose();
    renderer.forceContextLoss();
  };
}
