// The caricature studio page: knobs -> server -> mesh (typed arrays) -> three.js views.
//
// One request for a mesh is in flight at a time; knob changes made meanwhile
// are coalesced into the next request (the latest values win), so dragging a
// slider never queues stale work on the server.  The full quality flags are
// slow (self-intersection search): they are asked for once the knobs rest.
// window.studio is the page's own API (tests and benchmarks drive it).
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/OrbitControls.js';

const $ = (sel) => document.querySelector(sel);
const SKIN = new THREE.Color().setRGB(0.87, 0.74, 0.65, THREE.SRGBColorSpace);
const BACKGROUND = new THREE.Color().setRGB(0.925, 0.925, 0.925, THREE.SRGBColorSpace);
const REGION_COLOURS = [[0.25, 0.45, 0.9], [0.2, 0.7, 0.3], [0.85, 0.25, 0.3], [0.87, 0.74, 0.65]]
  .map(([r, g, b]) => new THREE.Color().setRGB(r, g, b, THREE.SRGBColorSpace));
// fixed lights in camera coordinates, as the stimuli renderer has them (stimuli/render.py)
const LIGHTS = [[[0.5, 0.6, 1.0], 2.6], [[-0.8, 0.1, 0.6], 0.8], [[0.0, 0.8, -0.6], 0.8]];
const FLAGS_DELAY_MS = 350;
const STUDY_METHODS_ORDER = ['edfm', 'sela', 'geo1', 'geo2', 'deep'];

// -- wire format (stimuli/studio/wire.py) -------------------------------------------
function decodeMessage(buffer) {
  const view = new DataView(buffer);
  const size = view.getUint32(0, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buffer, 4, size)));
  const start = 4 + size;
  const types = { float32: Float32Array, uint32: Uint32Array, int32: Int32Array };
  const arrays = {};
  for (const [name, spec] of Object.entries(header.arrays || {})) {
    arrays[name] = new types[spec.dtype](buffer, start + spec.offset, spec.length);
  }
  return { header, arrays };
}

class RequestError extends Error {
  constructor(message, status) { super(message); this.status = status; }
}

async function request(url, options = {}) {
  let response;
  try {
    response = await fetch(url, options);
  } catch (exc) {
    throw new RequestError(`the studio server does not answer (${exc.message})`, 0);
  }
  if (!response.ok) {
    let message = `${response.status} ${response.statusText}`;
    try { message = (await response.json()).error || message; } catch (_) { /* not JSON */ }
    throw new RequestError(message, response.status);
  }
  return response;
}
const postJSON = (url, body) => request(url, {
  method: 'POST', headers: { 'Content-Type': 'application/json' }, body: JSON.stringify(body) });

// -- framing: the stimuli's camera fit (stimuli/render.py, Framing.of) ------------------
function yawMatrix(deg) {
  const a = deg * Math.PI / 180, c = Math.cos(a), s = Math.sin(a);
  return [[c, 0, s], [0, 1, 0], [-s, 0, c]];
}
const mul = (m, p) => [m[0][0] * p[0] + m[0][1] * p[1] + m[0][2] * p[2],
  m[1][0] * p[0] + m[1][1] * p[1] + m[1][2] * p[2], m[2][0] * p[0] + m[2][1] * p[1] + m[2][2] * p[2]];
const mulT = (m, p) => [m[0][0] * p[0] + m[1][0] * p[1] + m[2][0] * p[2],
  m[0][1] * p[0] + m[1][1] * p[1] + m[2][1] * p[2], m[0][2] * p[0] + m[1][2] * p[1] + m[2][2] * p[2]];

function frame(sets, yaw, fovDeg, margin) {
  const lo = [Infinity, Infinity, Infinity], hi = [-Infinity, -Infinity, -Infinity];
  for (const p of sets) for (let i = 0; i < p.length; i += 3) for (let k = 0; k < 3; k++) {
    lo[k] = Math.min(lo[k], p[i + k]); hi[k] = Math.max(hi[k], p[i + k]);
  }
  const centre = [0, 1, 2].map((k) => (lo[k] + hi[k]) / 2);
  const tanHalf = Math.tan(fovDeg * Math.PI / 360) / margin;
  const R = yawMatrix(yaw);
  const rotated = (c, fn) => {
    for (const p of sets) for (let i = 0; i < p.length; i += 3) {
      fn(mul(R, [p[i] - c[0], p[i + 1] - c[1], p[i + 2] - c[2]]));
    }
  };
  const fit = (c) => {
    let need = 0;
    rotated(c, (q) => { need = Math.max(need, q[2] + Math.max(Math.abs(q[0]), Math.abs(q[1])) / tanHalf); });
    return need;
  };
  const shift = [0, 0];
  let c = centre, distance = 1;
  for (let round = 0; round < 5; round++) {
    const s = mulT(R, [shift[0], shift[1], 0]);
    c = [centre[0] + s[0], centre[1] + s[1], centre[2] + s[2]];
    distance = fit(c);
    if (round === 4) break;
    let umin = Infinity, umax = -Infinity, vmin = Infinity, vmax = -Infinity;
    rotated(c, (q) => {
      const depth = distance - q[2], u = q[0] / depth, v = q[1] / depth;
      umin = Math.min(umin, u); umax = Math.max(umax, u); vmin = Math.min(vmin, v); vmax = Math.max(vmax, v);
    });
    shift[0] += distance * (umin + umax) / 2; shift[1] += distance * (vmin + vmax) / 2;
  }
  return { centre: c, distance };
}

// -- views: one canvas, one camera, one scene per cell (scissored viewports) -----------------
class MultiView {
  constructor(container, settings) {
    this.container = container;
    this.settings = settings;
    this.renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
    this.renderer.setPixelRatio(Math.min(window.devicePixelRatio || 1, 2));
    this.renderer.setScissorTest(true);
    container.appendChild(this.renderer.domElement);
    this.camera = new THREE.PerspectiveCamera(settings.field_of_view, 1, 0.005, 50);
    this.camera.position.set(0, 0, 1);
    this.controls = new OrbitControls(this.camera, this.renderer.domElement);
    this.controls.enableDamping = false;
    this.controls.addEventListener('change', () => this.requestRender());
    this.controls.addEventListener('start', () => { this.userMoved = true; });
    this.userMoved = false;
    this.cells = [];
    this.frames = 0;
    this.pending = false;
    this.highlight = true;
    this.regions = false;
    this.topology = null;
    new ResizeObserver(() => this.resize()).observe(container);
    this.resize();
  }

  resize() {
    const w = this.container.clientWidth, h = this.container.clientHeight;
    if (w > 0 && h > 0) this.renderer.setSize(w, h, true);
    this.layout();
    this.requestRender();
  }

  setTopology(topology) {
    this.topology = topology;
    this.index = new THREE.BufferAttribute(topology.faces, 1);
    for (const cell of this.cells) cell.geometry.setIndex(this.index);
  }

  setCells(specs) {
    for (const cell of this.cells) { cell.label.remove(); cell.geometry.dispose(); }
    this.cells = specs.map((spec) => this.makeCell(spec));
    this.layout();
    this.requestRender();
  }

  makeCell(spec) {
    const scene = new THREE.Scene();
    scene.background = BACKGROUND;
    scene.add(new THREE.HemisphereLight(0xffffff, 0x8a8a8a, 0.55));
    const lights = LIGHTS.map(([dir, intensity]) => {
      const light = new THREE.DirectionalLight(0xffffff, intensity);
      light.userData.dir = new THREE.Vector3(...dir).normalize();
      scene.add(light); scene.add(light.target);
      return light;
    });
    const geometry = new THREE.BufferGeometry();
    if (this.index) geometry.setIndex(this.index);
    const material = new THREE.MeshStandardMaterial({ color: SKIN, roughness: 0.65, metalness: 0,
      side: THREE.DoubleSide, polygonOffset: true, polygonOffsetFactor: 1, polygonOffsetUnits: 1 });
    const mesh = new THREE.Mesh(geometry, material);
    mesh.visible = false;
    scene.add(mesh);
    const overlay = (colour) => {
      const m = new THREE.Mesh(new THREE.BufferGeometry(), new THREE.MeshBasicMaterial({
        color: colour, side: THREE.DoubleSide }));
      m.visible = false; scene.add(m); return m;
    };
    const flipped = overlay(0xe53935), crossing = overlay(0xff9800);
    const pins = new THREE.Points(new THREE.BufferGeometry(), new THREE.PointsMaterial({
      color: 0xd500f9, size: 5, sizeAttenuation: false }));
    pins.visible = false; scene.add(pins);
    const label = document.createElement('div');
    label.className = 'cell-label';
    label.dataset.cell = spec.id;
    this.container.appendChild(label);
    const cell = { ...spec, scene, lights, geometry, mesh, flipped, crossing, pins, label,
      positions: null, info: null, error: null, rect: [0, 0, 1, 1] };
    this.setLabel(cell, spec.title || spec.id);
    return cell;
  }

  cell(id) { return this.cells.find((c) => c.id === id); }

  layout() {
    const w = this.container.clientWidth, h = this.container.clientHeight, n = this.cells.length;
    if (!n || !w || !h) return;
    let best = 1, bestSize = 0;
    for (let cols = 1; cols <= n; cols++) {
      const rows = Math.ceil(n / cols), size = Math.min(w / cols, h / rows);
      if (size > bestSize) { bestSize = size; best = cols; }
    }
    const cols = best, rows = Math.ceil(n / cols), cw = w / cols, ch = h / rows;
    this.cells.forEach((cell, i) => {
      const col = i % cols, row = Math.floor(i / cols);
      cell.rect = [col * cw, row * ch, cw, ch];
      Object.assign(cell.label.style, { left: `${col * cw}px`, top: `${row * ch}px` });
    });
    this.cellAspect = cw / ch;
  }

  setMesh(id, positions, extras = {}) {
    const cell = this.cell(id);
    if (!cell) return;
    const attr = cell.geometry.getAttribute('position');
    if (attr && attr.array.length === positions.length) {
      attr.array.set(positions); attr.needsUpdate = true;
    } else {
      cell.geometry.setAttribute('position', new THREE.BufferAttribute(new Float32Array(positions), 3));
    }
    cell.geometry.computeVertexNormals();
    cell.geometry.computeBoundingSphere();
    cell.positions = cell.geometry.getAttribute('position').array;
    cell.mesh.visible = true;
    cell.info = extras.info || null;
    cell.textureColors = extras.colors && extras.colors.length === positions.length ? extras.colors : null;
    cell.error = null;
    this.setOffending(cell, extras.flipped, extras.crossing, extras.pinned);
    this.applyRegions(cell);
    this.requestRender();
  }

  clearMesh(id) {
    const cell = this.cell(id);
    if (!cell) return;
    cell.mesh.visible = false; cell.flipped.visible = false; cell.crossing.visible = false; cell.pins.visible = false;
    cell.positions = null; cell.info = null;
    this.requestRender();
  }

  trianglesGeometry(cell, triangles) {
    const faces = this.topology.faces, p = cell.positions;
    const out = new Float32Array(triangles.length * 9);
    triangles.forEach((t, k) => {
      for (let c = 0; c < 3; c++) {
        const v = faces[3 * t + c];
        out[9 * k + 3 * c] = p[3 * v]; out[9 * k + 3 * c + 1] = p[3 * v + 1]; out[9 * k + 3 * c + 2] = p[3 * v + 2];
      }
    });
    const g = new THREE.BufferGeometry();
    g.setAttribute('position', new THREE.BufferAttribute(out, 3));
    return g;
  }

  setOffending(cell, flipped, crossing, pinned) {
    cell.offending = { flipped: flipped || [], crossing: crossing || [], pinned: pinned || [] };
    for (const [obj, list] of [[cell.flipped, cell.offending.flipped], [cell.crossing, cell.offending.crossing]]) {
      obj.geometry.dispose();
      obj.geometry = list.length && cell.positions ? this.trianglesGeometry(cell, list) : new THREE.BufferGeometry();
      obj.visible = this.highlight && list.length > 0;
    }
    cell.pins.geometry.dispose();
    const pts = new Float32Array(cell.offending.pinned.length * 3);
    cell.offending.pinned.forEach((v, k) => pts.set(cell.positions.subarray(3 * v, 3 * v + 3), 3 * k));
    cell.pins.geometry = new THREE.BufferGeometry();
    cell.pins.geometry.setAttribute('position', new THREE.BufferAttribute(pts, 3));
    cell.pins.visible = this.highlight && pts.length > 0;
    this.requestRender();
  }

  setHighlight(on) {
    this.highlight = on;
    for (const cell of this.cells) if (cell.offending) this.setOffending(cell, cell.offending.flipped,
      cell.offending.crossing, cell.offending.pinned);
  }

  setRegions(on) { this.regions = on; for (const cell of this.cells) this.applyRegions(cell); this.requestRender(); }

  applyRegions(cell) {
    const regions = this.topology && this.topology.regions;
    const material = cell.mesh.material;
    if (!this.regions || !regions || !cell.positions) {
      if (cell.textureColors && cell.positions) {
        // a face fitted to a photo: its sRGB texture, in three.js's linear working space
        const c = cell.textureColors, lin = new Float32Array(c.length);
        for (let i = 0; i < c.length; i++) lin[i] = c[i] <= 0.04045 ? c[i] / 12.92 : ((c[i] + 0.055) / 1.055) ** 2.4;
        cell.geometry.setAttribute('color', new THREE.BufferAttribute(lin, 3));
        cell.colourKind = 'texture';
        material.vertexColors = true; material.color = new THREE.Color(1, 1, 1); material.needsUpdate = true;
        return;
      }
      if (material.vertexColors) { material.vertexColors = false; material.color = SKIN; material.needsUpdate = true; }
      return;
    }
    const n = cell.positions.length / 3;
    if (!cell.geometry.getAttribute('color') || cell.geometry.getAttribute('color').count !== n || cell.colourKind !== 'regions') {
      cell.colourKind = 'regions';
      const colours = new Float32Array(3 * n);
      for (let v = 0; v < n; v++) {
        for (let r = 0; r < 4; r++) {
          const w = regions[4 * v + r], c = REGION_COLOURS[r];
          colours[3 * v] += w * c.r; colours[3 * v + 1] += w * c.g; colours[3 * v + 2] += w * c.b;
        }
      }
      cell.geometry.setAttribute('color', new THREE.BufferAttribute(colours, 3));
    }
    material.vertexColors = true; material.color = new THREE.Color(1, 1, 1); material.needsUpdate = true;
  }

  setLabel(cell, html) { cell.label.innerHTML = html; }

  view(yaw) {
    const sets = this.cells.filter((c) => c.positions).map((c) => c.positions);
    if (!sets.length) return;
    const { centre, distance } = frame(sets, yaw, this.settings.field_of_view, this.settings.frame_margin);
    const a = yaw * Math.PI / 180;
    // the stimuli turn the mesh by +yaw and keep the camera on +z: the same
    // picture as the camera turned by -yaw around the framing centre
    this.controls.target.set(...centre);
    this.camera.up.set(0, 1, 0);
    this.camera.position.set(centre[0] - distance * Math.sin(a), centre[1], centre[2] + distance * Math.cos(a));
    this.camera.lookAt(...centre);
    this.controls.update();
    this.currentYaw = yaw;
    this.requestRender();
  }

  requestRender() {
    if (this.pending) return;
    this.pending = true;
    requestAnimationFrame(() => { this.pending = false; this.render(); });
  }

  render() {
    const w = this.container.clientWidth, h = this.container.clientHeight;
    if (!w || !h) return;
    const aspect = this.cellAspect || 1;
    // the stimuli are square: keep their field of view across the narrower side
    const fov = this.settings.field_of_view;
    this.camera.fov = aspect >= 1 ? fov
      : 2 * Math.atan(Math.tan(fov * Math.PI / 360) / aspect) * 180 / Math.PI;
    this.camera.aspect = aspect;
    this.camera.updateProjectionMatrix();
    const toCamera = this.camera.quaternion;
    for (const cell of this.cells) {
      const [x, y, cw, ch] = cell.rect;
      const bottom = h - y - ch;
      this.renderer.setViewport(x, bottom, cw, ch);
      this.renderer.setScissor(x, bottom, cw, ch);
      for (const light of cell.lights) {
        light.target.position.copy(this.controls.target);
        light.position.copy(light.userData.dir).applyQuaternion(toCamera).add(this.controls.target);
      }
      this.renderer.render(cell.scene, this.camera);
    }
    this.frames += 1;
  }
}

// -- knobs ------------------------------------------------------------------------------------
function niceStep(low, high) {
  const raw = (high - low) / 100, exp = Math.pow(10, Math.floor(Math.log10(raw)));
  for (const m of [5, 2.5, 1]) if (m * exp <= raw) return m * exp;
  return exp;
}
const decimals = (step) => Math.max(0, Math.ceil(-Math.log10(step) + 1e-9) + (String(step).includes('25') ? 1 : 0));
const short = (x) => String(Number(Number(x).toPrecision(6)));
const fmtRange = (p) => `[${p.low === null ? '−∞' : short(p.low)}, ${p.high === null ? '∞' : short(p.high)}]`;

function groupOf(name) {
  if (name.startsWith('curvature_')) return 'curvature (gradient EDFM, f_grad per region)';
  if (name.startsWith('proportion_')) return 'proportions (kNN caricature shape, f_prop per region)';
  return null;
}

// -- the page -----------------------------------------------------------------------------------
class Studio {
  constructor() {
    this.methods = {};
    this.params = {};          // method -> {name: value} as the page holds them
    this.touchedSeed = {};     // method -> whether its seed was set by hand (else build seed + index)
    this.identity = null;
    this.method = null;
    this.mode = 'compare';
    this.topologies = {};
    this.latencies = [];
    this.shownKey = null;
    this.wanted = null;
    this.inflight = null;
    this.waiters = [];
    this.flagsFor = null;
    this.fullFlags = null;
    this.fastFlags = null;
    this.errorText = '';
    this.gridBusy = false;
    this.ops = 0;              // page operations in progress (whenIdle waits for them)
    this.expression = { name: 'neutral', strength: 1 };
  }

  async track(promise) {
    this.ops += 1;
    try { return await promise; } finally { this.ops -= 1; }
  }

  async init() {
    this.settings = await (await request('api/state')).json();
    const methods = await (await request('api/methods')).json();
    this.expressions = await (await request('api/expressions')).json();
    for (const m of methods) {
      this.methods[m.id] = m;
      this.params[m.id] = Object.fromEntries(m.params.filter((p) => p.default !== null)
        .map((p) => [p.name, p.default]));
    }
    for (const [m, given] of Object.entries(this.settings.params || {})) {
      if (this.params[m]) Object.assign(this.params[m], given);
      if (given && 'seed' in given) this.touchedSeed[m] = true;
    }
    this.view = new MultiView($('#viewer'), this.settings);
    this.bindControls();
    this.fillMethods();
    this.fillExpressions();
    $('#seed').value = this.settings.seed;
    $('#count').value = this.settings.count;
    $('#source').textContent = this.settings.source === 'folder'
      ? `faces from ${this.settings.faces}` : 'built-in identities (stimuli build: seed, identities)';
    $('#builtin-identity').hidden = this.settings.source === 'folder';
    this.fillPresetList(this.settings.presets);
    await this.loadIdentities();
    const first = STUDY_METHODS_ORDER.find((m) => this.methods[m] && !this.methods[m].error) || Object.keys(this.methods)[0];
    this.setModeCells();
    await this.selectMethod(first, { initial: true });
    await this.selectIdentity(0);
    this.view.view(this.settings.study_yaw);
    this.setStatus('ready');
  }

  setStatus(text) { $('#status').textContent = text; }

  // identity ----------------------------------------------------------------------------------
  async loadIdentities() {
    const qs = this.settings.source === 'folder' ? '' : `?seed=${encodeURIComponent($('#seed').value)}&count=${encodeURIComponent($('#count').value)}`;
    try {
      this.identities = await (await request(`api/identities${qs}`)).json();
      this.showError('');
    } catch (exc) { this.showError(exc.message); return false; }
    const select = $('#identity');
    select.replaceChildren(...this.identities.map((it, i) => new Option(it.label, String(i))));
    return true;
  }

  async selectIdentity(i) {
    const entry = this.identities[i];
    if (!entry) return;
    $('#identity').value = String(i);
    this.identity = entry.identity;
    this.identityIndex = i;
    const msg = await this.fetchMesh({ identity: this.identity, method: 'original', params: {} });
    this.original = msg;
    await this.ensureTopology(msg.header.topology);
    for (const id of ['original']) if (this.view.cell(id)) this.view.setMesh(id, msg.arrays.positions, { colors: msg.arrays.colors, info: msg.header });
    this.shownKey = null;
    await this.refreshAll();
  }

  async ensureTopology(key) {
    if (!this.topologies[key]) {
      const buf = await (await request(`api/topology/${key}`)).arrayBuffer();
      const { header, arrays } = decodeMessage(buf);
      this.topologies[key] = { key, faces: arrays.faces, border: arrays.border, regions: arrays.regions || null, header };
    }
    if (!this.view.topology || this.view.topology.key !== key) this.view.setTopology(this.topologies[key]);
  }

  async fetchMesh(body) {
    const response = await postJSON('api/mesh', body);
    return decodeMessage(await response.arrayBuffer());
  }

  // methods and knobs ---------------------------------------------------------------------------
  fillMethods() {
    const select = $('#method');
    const ids = [...STUDY_METHODS_ORDER.filter((m) => this.methods[m]),
      ...Object.keys(this.methods).filter((m) => !STUDY_METHODS_ORDER.includes(m))];
    select.replaceChildren(...ids.map((m) => {
      const info = this.methods[m];
      const note = info.study ? '' : (info.source && info.source !== 'builtin'
        ? ` (${info.source === 'entry_point' ? 'installed' : info.source}: ${info.label || m})`
        : ' (not a paper method)');
      const o = new Option(`${m}${note}`, m);
      return o;
    }));
    const box = $('#save-methods');
    box.querySelectorAll('label').forEach((l) => l.remove());
    for (const m of ids) {
      const label = document.createElement('label');
      const cb = document.createElement('input');
      cb.type = 'checkbox'; cb.value = m; cb.checked = this.methods[m].study;
      label.append(cb, ` ${m}`);
      box.appendChild(label);
    }
  }

  async selectMethod(m, { initial = false } = {}) {
    this.method = m;
    $('#method').value = m;
    const info = this.methods[m];
    $('#method-summary').textContent = info.summary + (info.error ? ` — ${info.error}` : '');
    const presets = Object.keys(info.presets || {});
    $('#preset-label').hidden = !presets.length;
    $('#preset').replaceChildren(new Option('(apply a preset)', ''), ...presets.map((p) => new Option(p, p)));
    this.buildKnobs();
    this.shownKey = null;
    if (!initial) await this.refreshAll();
  }

  buildKnobs() {
    const box = $('#knobs');
    box.replaceChildren();
    const info = this.methods[this.method];
    let group = null;
    for (const p of info.params) {
      const g = groupOf(p.name);
      if (g && g !== group) {
        const title = document.createElement('div'); title.className = 'group-title'; title.textContent = g;
        box.appendChild(title);
      }
      group = g;
      box.appendChild(this.knob(p));
    }
    if (!info.params.length) box.textContent = 'no parameters';
  }

  knob(p) {
    const div = document.createElement('div');
    div.className = 'knob';
    div.dataset.param = p.name;
    div.title = p.help || '';
    const name = document.createElement('div');
    name.className = 'name';
    const numeric = p.kind === 'float' || p.kind === 'int';
    name.innerHTML = `<span>${p.name}</span><span class="range">${numeric ? fmtRange(p) : (p.choices ? p.choices.join(' | ') : p.kind)}</span>`;
    div.appendChild(name);
    const value = this.params[this.method][p.name];
    const isSeed = p.name === 'seed' && !this.touchedSeed[this.method];
    if (numeric && p.low !== null && p.high !== null) {
      const step = p.kind === 'int' ? 1 : niceStep(p.low, p.high);
      const slider = Object.assign(document.createElement('input'), { type: 'range', min: p.low, max: p.high, step,
        value: value ?? p.low });
      slider.setAttribute('aria-label', p.name);
      const number = Object.assign(document.createElement('input'), { type: 'number', step: 'any', value: value ?? '' });
      number.setAttribute('aria-label', `${p.name} value`);
      const digits = p.kind === 'int' ? 0 : decimals(step);
      slider.addEventListener('input', () => {
        const v = p.kind === 'int' ? Math.round(slider.valueAsNumber) : Number(slider.valueAsNumber.toFixed(digits));
        number.value = v;
        this.setValue(p, v, performance.now());
      });
      number.addEventListener('change', () => this.typed(p, number, slider));
      div.append(slider, number);
    } else if (numeric) {
      div.classList.add('wide-input');
      const number = Object.assign(document.createElement('input'), { type: 'number', step: p.kind === 'int' ? 1 : 'any',
        value: isSeed ? '' : (value ?? ''), placeholder: isSeed ? 'auto: build seed + identity index' : '' });
      number.setAttribute('aria-label', `${p.name} value`);
      number.addEventListener('change', () => this.typed(p, number, null));
      div.append(number);
    } else if (p.choices) {
      div.classList.add('wide-input');
      const select = document.createElement('select');
      select.setAttribute('aria-label', p.name);
      select.append(...p.choices.map((c) => new Option(c, c)));
      select.value = value;
      select.addEventListener('change', () => this.setValue(p, select.value, performance.now()));
      div.append(select);
    } else if (p.kind === 'bool') {
      const cb = Object.assign(document.createElement('input'), { type: 'checkbox', checked: !!value });
      cb.setAttribute('aria-label', p.name);
      cb.addEventListener('change', () => this.setValue(p, cb.checked, performance.now()));
      div.append(cb);
    } else {
      div.classList.add('wide-input');
      const text = Object.assign(document.createElement('input'), { type: 'text', value: value ?? '',
        placeholder: p.help || p.kind });
      text.setAttribute('aria-label', p.name);
      text.addEventListener('change', () => this.setValue(p, text.value.trim() || null, performance.now()));
      div.append(text);
    }
    return div;
  }

  typed(p, number, slider) {
    const raw = number.value.trim();
    if (raw === '') {
      if (p.name === 'seed') { this.touchedSeed[this.method] = false; delete this.params[this.method].seed; }
      else this.params[this.method][p.name] = p.default;
      return this.requestRefresh(performance.now());
    }
    const v = Number(raw);
    if (p.name === 'seed') this.touchedSeed[this.method] = true;
    if (slider && Number.isFinite(v)) slider.value = v;
    this.setValue(p, Number.isFinite(v) ? v : raw, performance.now());
  }

  setValue(p, v, t0) {
    this.params[this.method][p.name] = v;
    if (p.name === 'seed') this.touchedSeed[this.method] = v !== null;
    return this.requestRefresh(t0);
  }

  paramsFor(m) {
    const out = { ...this.params[m] };
    if (!this.touchedSeed[m]) delete out.seed;   // the build's own seed: build seed + identity index
    for (const [k, v] of Object.entries(out)) if (v === null || v === '') delete out[k];
    return out;
  }

  applyPreset(name) {
    const values = this.methods[this.method].presets[name];
    if (!values) return;
    Object.assign(this.params[this.method], values);
    this.buildKnobs();
    this.requestRefresh(performance.now());
  }

  resetDefaults() {
    const info = this.methods[this.method];
    this.params[this.method] = Object.fromEntries(info.params.filter((p) => p.default !== null).map((p) => [p.name, p.default]));
    this.touchedSeed[this.method] = false;
    this.buildKnobs();
    this.requestRefresh(performance.now());
  }

  // requests ----------------------------------------------------------------------------------------
  expressionBody() {
    return this.expression.name === 'neutral' ? {} : { expression: { ...this.expression } };
  }

  currentBody() {
    return { identity: this.identity, method: this.method, params: this.paramsFor(this.method), ...this.expressionBody() };
  }

  fillExpressions() {
    const info = this.expressions;
    $('#expression-box').hidden = !info.expressions.length;
    if (!info.expressions.length) return;
    $('#expression').replaceChildren(...info.expressions.map((e) => new Option(e, e)));
    $('#strength').max = info.max_strength;
    $('#strength-range').textContent = `[0, ${short(info.max_strength)}]`;
  }

  setExpression(name, strength) {
    if (name !== undefined && name !== null) { this.expression.name = name; $('#expression').value = name; }
    if (strength !== undefined && strength !== null) {
      this.expression.strength = strength; $('#strength').value = strength; $('#strength-value').value = strength;
    }
    this.shownKey = null;
    return this.requestRefresh(performance.now());
  }

  requestRefresh(t0) {
    if (this.mode !== 'compare') return this.refreshGrid();
    const body = this.currentBody();
    const key = JSON.stringify(body);
    this.wanted = { key, body, t0: this.wanted ? Math.min(this.wanted.t0, t0) : t0 };
    const promise = new Promise((resolve, reject) => this.waiters.push({ key, resolve, reject }));
    promise.catch(() => {});  // the page shows the message; a caller that awaits still gets it
    this.pump();
    return promise;
  }

  async pump() {
    if (this.inflight) return;
    while (this.wanted) {
      const job = this.wanted;
      this.wanted = null;
      this.inflight = job;
      this.setStatus('computing…');
      try {
        const msg = await this.fetchMesh(job.body);
        await this.ensureTopology(msg.header.topology);
        this.showResult(msg, job);
        const ms = performance.now() - job.t0;   // the mesh is in the geometry buffer now
        this.latencies.push({ method: job.body.method, ms, server_ms: msg.header.seconds * 1000 });
        this.settle(job.key, null, msg.header);
        this.setStatus(`${job.body.method}: ${ms.toFixed(0)} ms (server ${(msg.header.seconds * 1000).toFixed(0)} ms)`);
      } catch (exc) {
        this.showError(exc.message);
        this.markStale(exc.message);
        this.settle(job.key, exc, null);
        this.setStatus('refused');
      } finally {
        this.inflight = null;
      }
    }
  }

  settle(key, error, header) {
    const left = [];
    for (const w of this.waiters) {
      if (w.key === key) (error ? w.reject(error) : w.resolve(header));
      else if (!this.wanted && !this.inflight) (error ? w.reject(error) : w.resolve(header));
      else left.push(w);
    }
    this.waiters = left;
  }

  showResult(msg, job) {
    this.shownKey = job.key;
    this.shown = { ...msg.header, key: job.key };
    this.showError('');
    this.knobValidity(null);
    this.fastFlags = msg.header.fast_flags;
    this.fullFlags = null;
    if (this.view.cell('result')) {
      this.view.setMesh('result', msg.arrays.positions, { colors: msg.arrays.colors, info: msg.header,
        flipped: Array.from(msg.arrays.flipped || []),
        pinned: msg.header.fast_flags && msg.header.fast_flags.expect_fixed ? Array.from(msg.arrays.moved_fixed || []) : [] });
      this.view.setLabel(this.view.cell('result'), `<b>${msg.header.method}</b>${exprLabel(msg.header)} ${this.flagBadge(msg.header.fast_flags)}`);
      this.view.cell('result').label.classList.remove('stale');
    }
    this.renderFlags();
    this.scheduleFlags(job);
  }

  markStale(message) {
    const cell = this.view.cell('result');
    if (cell && cell.positions) {
      cell.label.classList.add('stale');
      this.view.setLabel(cell, `<b>${this.shown ? this.shown.method : ''}</b> last valid result<span class="err">${escapeHtml(message)}</span>`);
    }
    this.knobValidity(message);
  }

  knobValidity(message) {
    document.querySelectorAll('.knob').forEach((k) => {
      k.classList.toggle('invalid', !!message && message.includes(`parameter ${k.dataset.param}=`));
    });
  }

  showError(text) {
    this.errorText = text || '';
    const box = $('#error');
    box.hidden = !text;
    box.textContent = text || '';
  }

  // the thresholds of generators.quality_flags' "ok" (stimuli/studio/limits.py sends every one)
  flippedTooMuch(f) {
    return f.flipped_area_fraction > this.settings.quality_limits.flipped_area_fraction;
  }

  crossingTooMuch(f) {
    const allowed = this.settings.quality_limits.new_self_intersections_per_triangle * f.n_triangles;
    return f.self_intersections > f.self_intersections_original + allowed;
  }

  fixedMovedTooMuch(move) {
    return move > this.settings.quality_limits.fixed_tolerance;
  }

  flagBadge(f) {
    if (!f) return '';
    const bad = this.flippedTooMuch(f) || (f.expect_fixed && f.moved_fixed_vertices > 0);
    return `<span class="badge ${bad ? 'bad' : (f.flipped_triangles ? 'warn' : 'ok')}">${f.flipped_triangles} flipped</span>`;
  }

  scheduleFlags(job) {
    clearTimeout(this.flagsTimer);
    this.flagsTimer = setTimeout(() => this.fetchFlags(job), FLAGS_DELAY_MS);
  }

  async fetchFlags(job) {
    if (this.flagsBusy) { this.flagsAgain = job; return; }
    if (job.key !== this.shownKey) return;
    this.flagsBusy = true;
    $('#flags-state').textContent = 'computing self-intersections…';
    try {
      const flags = await (await postJSON('api/flags', job.body)).json();
      if (job.key === this.shownKey) {
        this.fullFlags = flags;
        this.renderFlags();
        const cell = this.view.cell('result');
        if (cell) this.view.setOffending(cell, flags.flipped, flags.self_intersecting,
          flags.expect_fixed ? flags.moved_fixed : []);
      }
    } catch (exc) {
      if (job.key === this.shownKey) $('#flags-state').textContent = `flags failed: ${exc.message}`;
    } finally {
      this.flagsBusy = false;
      const again = this.flagsAgain; this.flagsAgain = null;
      if (again && again.key === this.shownKey) this.fetchFlags(again);
    }
  }

  renderFlags() {
    const body = $('#flags-table tbody');
    const f = this.fullFlags, fast = this.fastFlags;
    const rows = [];
    const num = (x, d = 3) => (x === null || x === undefined ? '–' : Number(x).toFixed(d));
    const mm = (x) => (x === null || x === undefined ? '–' : `${(x * 1000).toFixed(3)} mm`);
    if (!fast && !f) { body.replaceChildren(); $('#flags-state').textContent = 'no result yet'; return; }
    if (f) rows.push(['verdict', f.ok ? '<span class="ok">ok</span>' : '<span class="bad">flagged</span>', 'verdict']);
    const src = f || fast;
    const flipped = src.flipped_triangles, nT = src.n_triangles;
    const area = src.flipped_area_fraction;
    rows.push(['flipped triangles', `<span class="${this.flippedTooMuch(src) ? 'bad' : flipped ? 'warn' : 'ok'}">${flipped}</span> / ${nT}`
      + (area !== undefined ? `<br><span class="muted">${(area * 100).toFixed(2)} % of the area</span>` : '')]);
    rows.push(['self-intersections', f ? `<span class="${this.crossingTooMuch(f) ? 'bad' : f.self_intersections > f.self_intersections_original ? 'warn' : 'ok'}">${f.self_intersections}</span> (input ${f.self_intersections_original})` : '…']);
    const move = f ? f.fixed_vertex_movement : fast.fixed_vertex_movement;
    const expect = (f || fast).expect_fixed;
    rows.push(['fixed-vertex movement', `<span class="${expect && this.fixedMovedTooMuch(move) ? 'bad' : ''}">${mm(move)}</span>${expect ? '' : ' <span class="muted">(free)</span>'}`]);
    if (f) {
      rows.push(['scale drift', `${(f.scale_drift * 100).toFixed(1)} %`]);
      rows.push(['log area-ratio spread', num(f.log_area_ratio_spread)]);
      rows.push(['max displacement', mm(f.max_displacement)]);
      if (f.distinctiveness_before) {
        rows.push(['distance from mean', `${mm(f.distinctiveness_before.distance_from_mean)} → ${mm(f.distinctiveness_after.distance_from_mean)}`]);
        rows.push(['Mahalanobis norm', `${num(f.distinctiveness_before.mahalanobis, 2)} → ${num(f.distinctiveness_after.mahalanobis, 2)}`]);
      }
    }
    body.replaceChildren(...rows.map(([k, v, cls]) => {
      const tr = document.createElement('tr');
      if (cls) tr.className = cls;
      tr.innerHTML = `<td>${k}</td><td>${v}</td>`;
      return tr;
    }));
    $('#flags-state').textContent = f ? `full flags (${f.seconds.toFixed(1)} s)` : 'fast flags; full flags follow…';
  }

  // modes and grids ----------------------------------------------------------------------------------
  setMode(mode) {
    this.mode = mode;
    document.querySelectorAll('#modes button').forEach((b) => b.setAttribute('aria-selected', String(b.dataset.mode === mode)));
    $('#flags').hidden = mode !== 'compare';
    $('#grid-count-label').hidden = mode !== 'identities';
    this.setModeCells();
    this.view.resize();
    this.view.userMoved = false;
    this.shownKey = null;
    return this.refreshAll();
  }

  setModeCells() {
    if (this.mode === 'compare') {
      this.view.setCells([{ id: 'original', title: '<b>original</b>' }, { id: 'result', title: '<b>result</b>' }]);
      if (this.original) this.view.setMesh('original', this.original.arrays.positions, { colors: this.original.arrays.colors, info: this.original.header });
    } else if (this.mode === 'methods') {
      this.view.setCells([{ id: 'original', title: '<b>original</b>' },
        ...STUDY_METHODS_ORDER.filter((m) => this.methods[m]).map((m) => ({ id: `m:${m}`, title: `<b>${m}</b>`, method: m }))]);
      if (this.original) this.view.setMesh('original', this.original.arrays.positions, { colors: this.original.arrays.colors, info: this.original.header });
    } else {
      const n = Math.min(Number($('#grid-count').value), this.identities.length);
      this.view.setCells(this.identities.slice(0, n).map((it, i) => ({ id: `i:${i}`, title: `<b>${it.name}</b>`, identityIndex: i })));
    }
  }

  async refreshAll() {
    if (this.mode === 'compare') {
      if (this.original && this.view.cell('original') && !this.view.cell('original').positions) {
        this.view.setMesh('original', this.original.arrays.positions, { colors: this.original.arrays.colors, info: this.original.header });
      }
      try { await this.requestRefresh(performance.now()); } catch (_) { /* shown on the page */ }
      if (!this.view.userMoved) this.view.view(this.view.currentYaw ?? this.settings.study_yaw);
    } else {
      await this.refreshGrid();
    }
  }

  // One grid pass at a time; changes made during a pass restart it with the
  // latest values (as the single view coalesces its requests).
  refreshGrid() {
    this.gridWanted = true;
    if (!this.gridRun) {
      this.gridRun = (async () => {
        this.gridBusy = true;
        try {
          while (this.gridWanted && this.mode !== 'compare') {
            this.gridWanted = false;
            await this.fillGrid();
          }
        } finally {
          this.gridWanted = false;
          this.gridBusy = false;
          this.gridRun = null;
        }
        if (!this.view.userMoved) this.view.view(this.view.currentYaw ?? this.settings.study_yaw);
        this.view.requestRender();
      })();
    }
    return this.gridRun;
  }

  async fillGrid() {
    const cells = this.view.cells.filter((c) => c.id !== 'original');
    for (const cell of cells) {
      if (this.gridWanted || this.mode === 'compare') return;   // newer values: start over
      const method = cell.method || this.method;
      const identity = cell.identityIndex !== undefined ? this.identities[cell.identityIndex].identity : this.identity;
      const body = { identity, method, params: this.paramsFor(method), ...this.expressionBody() };
      const key = JSON.stringify(body);
      if (cell.key === key) continue;                           // already showing these values
      const name = cell.method || this.identities[cell.identityIndex].name;
      try {
        const msg = await this.fetchMesh(body);
        await this.ensureTopology(msg.header.topology);
        this.view.setMesh(cell.id, msg.arrays.positions, { colors: msg.arrays.colors, info: msg.header, flipped: Array.from(msg.arrays.flipped || []),
          pinned: msg.header.fast_flags.expect_fixed ? Array.from(msg.arrays.moved_fixed || []) : [] });
        this.view.setLabel(cell, `<b>${name}</b>${this.mode === 'identities' ? ` · ${body.method}` : ''}${exprLabel(msg.header)} ${this.flagBadge(msg.header.fast_flags)}`);
        cell.key = key;
      } catch (exc) {
        cell.error = exc.message;
        cell.key = null;
        this.view.clearMesh(cell.id);
        this.view.setLabel(cell, `<b>${name}</b><span class="err">${escapeHtml(exc.message)}</span>`);
      }
    }
  }

  // presets ---------------------------------------------------------------------------------------------
  fillPresetList(names) {
    $('#load-preset').replaceChildren(new Option('(saved presets)', ''), ...(names || []).map((n) => new Option(n, n)));
  }

  async savePreset({ name, methods, overwrite } = {}) {
    name = name ?? $('#preset-name').value.trim();
    methods = methods ?? [...document.querySelectorAll('#save-methods input:checked')].map((cb) => cb.value);
    overwrite = overwrite ?? $('#overwrite').checked;
    const params = Object.fromEntries(methods.map((m) => [m, this.paramsFor(m)]));
    const identity = this.identity || {};
    try {
      const saved = await (await postJSON('api/presets', { name, methods, params, overwrite,
        seed: identity.seed ?? this.settings.seed, identities: identity.count ?? this.settings.count })).json();
      $('#saved').hidden = false;
      $('#saved-path').textContent = saved.path;
      $('#saved-command').textContent = saved.command + (this.expression.name !== 'neutral'
        ? `\n(the ${this.expression.name} expression preview is not part of the preset)` : '');
      this.fillPresetList(saved.presets);
      this.showError('');
      return saved;
    } catch (exc) {
      this.showError(exc.message);
      throw exc;
    }
  }

  async loadPreset(name) {
    if (!name) return;
    try {
      const table = await (await request(`api/presets/${encodeURIComponent(name)}`)).json();
      for (const [m, given] of Object.entries(table.params || {})) {
        if (!this.params[m]) continue;
        Object.assign(this.params[m], given);
        this.touchedSeed[m] = 'seed' in given;
      }
      if (this.settings.source !== 'folder') {
        if (table.seed !== undefined) $('#seed').value = table.seed;
        if (table.identities !== undefined) $('#count').value = table.identities;
        await this.loadIdentities();
      }
      $('#preset-name').value = name;
      this.buildKnobs();
      await this.selectIdentity(Math.min(this.identityIndex || 0, this.identities.length - 1));
    } catch (exc) { this.showError(exc.message); }
  }

  // controls -------------------------------------------------------------------------------------------------
  bindControls() {
    $('#method').addEventListener('change', (e) => this.track(this.selectMethod(e.target.value)));
    $('#identity').addEventListener('change', (e) => this.track(this.selectIdentity(Number(e.target.value))));
    for (const id of ['#seed', '#count']) {
      $(id).addEventListener('change', () => this.track((async () => {
        if (await this.loadIdentities()) await this.selectIdentity(Math.min(this.identityIndex || 0, this.identities.length - 1));
        if (this.mode === 'identities') { this.setModeCells(); await this.refreshGrid(); }
      })()));
    }
    $('#upload').addEventListener('change', (e) => this.track(this.upload(e.target.files[0])));
    $('#upload-photo').addEventListener('change', (e) => this.track(this.uploadPhoto(e.target.files[0])));
    $('#preset').addEventListener('change', (e) => { this.applyPreset(e.target.value); e.target.value = ''; });
    $('#reset').addEventListener('click', () => this.resetDefaults());
    $('#expression').addEventListener('change', (e) => this.setExpression(e.target.value, null));
    $('#strength').addEventListener('input', (e) => {
      const v = Number(e.target.valueAsNumber.toFixed(2));
      $('#strength-value').value = v;
      this.setExpression(null, v);
    });
    $('#strength-value').addEventListener('change', (e) => this.setExpression(null, Number(e.target.value)));
    $('#study-view').addEventListener('click', () => this.view.view(this.settings.study_yaw));
    $('#front-view').addEventListener('click', () => this.view.view(0));
    $('#highlight').addEventListener('change', (e) => this.view.setHighlight(e.target.checked));
    $('#regions').addEventListener('change', (e) => this.view.setRegions(e.target.checked));
    $('#grid-count').addEventListener('change', () => { this.setModeCells(); this.track(this.refreshGrid()); });
    document.querySelectorAll('#modes button').forEach((b) => b.addEventListener('click', () => this.track(this.setMode(b.dataset.mode))));
    $('#save').addEventListener('click', () => this.track(this.savePreset()).catch(() => {}));
    $('#load-preset').addEventListener('change', (e) => this.track(this.loadPreset(e.target.value)));
  }

  async upload(file) {
    if (!file) return;
    const form = new FormData();
    form.append('mesh', file);
    try {
      const out = await (await request('api/upload', { method: 'POST', body: form })).json();
      this.identities = out.identities;
      $('#identity').replaceChildren(...this.identities.map((it, i) => new Option(it.label, String(i))));
      const i = this.identities.findIndex((it) => it.identity.kind === 'upload' && it.identity.name === out.identity.name);
      await this.selectIdentity(i);
      this.view.view(this.settings.study_yaw);
    } catch (exc) { this.showError(exc.message); }
  }

  async uploadPhoto(file) {
    if (!file) return;
    const form = new FormData();
    form.append('photo', file);
    $('#photo-fit').textContent = 'fitting the face to the photo...';
    try {
      const out = await (await request('api/upload-photo', { method: 'POST', body: form })).json();
      this.identities = out.identities;
      $('#identity').replaceChildren(...this.identities.map((it, i) => new Option(it.label, String(i))));
      const i = this.identities.findIndex((it) => it.identity.kind === 'upload' && it.identity.name === out.identity.name);
      const cam = out.fit.camera || {};
      $('#photo-fit').textContent = `fitted: landmark error ${out.fit.reprojection_error_px.toFixed(2)} px, ` +
        `face ${out.fit.face_width_px.toFixed(0)} px wide, yaw ${Number(cam.yaw_deg || 0).toFixed(1)}°, ` +
        `${Math.round(100 * out.fit.observed_fraction)} % of the texture from the photo`;
      await this.selectIdentity(i);
      this.view.view(this.settings.study_yaw);
    } catch (exc) { $('#photo-fit').textContent = ''; this.showError(exc.message); }
  }

  whenIdle() {
    return new Promise((resolve) => {
      const check = () => (!this.inflight && !this.wanted && !this.gridBusy && !this.ops ? resolve() : setTimeout(check, 10));
      check();
    });
  }
}

const exprLabel = (h) => (h.expression ? ` · ${h.expression[0]} ${h.expression[1]}` : '');

function escapeHtml(s) {
  return String(s).replace(/[&<>"']/g, (c) => ({ '&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;', "'": '&#39;' }[c]));
}

// -- the page's API (tests, benchmarks, the console) -----------------------------------------------------------
const studio = new Studio();
window.studio = {
  ready: studio.init().catch((exc) => { studio.showError(`the studio could not start: ${exc.message}`); throw exc; }),
  state: () => ({ identity: studio.identity, method: studio.method, mode: studio.mode,
    params: studio.paramsFor(studio.method), allParams: Object.fromEntries(Object.keys(studio.params).map((m) => [m, studio.paramsFor(m)])) }),
  selectMethod: (m) => studio.selectMethod(m),
  selectIdentity: (i) => studio.selectIdentity(i),
  setParam: (name, value) => {
    const p = studio.methods[studio.method].params.find((q) => q.name === name);
    if (!p) return Promise.reject(new Error(`no parameter ${name}`));
    const knob = document.querySelector(`.knob[data-param="${name}"]`);
    if (knob) {
      const number = knob.querySelector('input[type=number]'), slider = knob.querySelector('input[type=range]');
      if (number) number.value = value; if (slider) slider.value = value;
    }
    return studio.setValue(p, value, performance.now());
  },
  setMode: (mode) => studio.setMode(mode),
  setExpression: (name, strength) => studio.setExpression(name, strength),
  whenIdle: () => studio.whenIdle(),
  positions: (cell = 'result') => { const c = studio.view.cell(cell); return c && c.positions ? Array.from(c.positions) : null; },
  textured: (cell = 'result') => { const c = studio.view.cell(cell); return !!(c && c.textureColors && c.mesh.material.vertexColors); },
  textureColors: (cell = 'result') => { const c = studio.view.cell(cell); return c && c.textureColors ? Array.from(c.textureColors) : null; },
  shown: (cell = 'result') => { const c = studio.view.cell(cell); return c && c.positions ? c.info : null; },
  cells: () => studio.view.cells.map((c) => ({ id: c.id, method: c.info ? c.info.method : null,
    identity: c.info ? c.info.identity : null, given: c.info ? c.info.given : null,
    digest: c.info ? c.info.digest : null, error: c.error || null, label: c.label.textContent })),
  error: () => studio.errorText,
  fastFlags: () => studio.fastFlags,
  flags: () => studio.fullFlags,
  offending: (cell = 'result') => { const c = studio.view.cell(cell); return c && c.offending ? c.offending : null; },
  latencies: () => studio.latencies.slice(),
  frames: () => studio.view.frames,
  studyView: () => studio.view.view(studio.settings.study_yaw),
  frontView: () => studio.view.view(0),
  camera: () => ({ position: studio.view.camera.position.toArray(), target: studio.view.controls.target.toArray() }),
  savePreset: (options) => studio.savePreset(options),
  loadPreset: (name) => studio.loadPreset(name),
};
