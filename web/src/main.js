// Occlude live viewer: one BufferGeometry per sector, streamed from `occlude serve`.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { decode, encodeAuth, T } from './protocol.js';

const params = new URLSearchParams(location.search);
const token = params.get('token');
const canvas = document.getElementById('view');
const statusEl = document.getElementById('status');
const countsEl = document.getElementById('counts');

const renderer = new THREE.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
renderer.setPixelRatio(Math.min(window.devicePixelRatio, 2));
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x16181d);
const camera = new THREE.PerspectiveCamera(50, 1, 0.05, 200);
camera.position.set(4.4, 5.9, -5.4);
const controls = new OrbitControls(camera, canvas);
controls.target.set(0, 0.6, 0);
controls.update();
scene.add(new THREE.AxesHelper(0.5));

// Colour modes: 0 = world normal, 1 = level of detail (shaded).
const LOD_COLOURS = [0x4cc3ff, 0x8bd45a, 0xf2c14e, 0xef6f6c, 0xb48ef0];
let colourMode = params.get('colour') === 'lod' ? 1 : 0;
const vertexShader = `
  varying vec3 vNormal;
  void main() {
    vNormal = normal;
    gl_Position = projectionMatrix * modelViewMatrix * vec4(position, 1.0);
  }`;
const fragmentShader = `
  uniform int mode;
  uniform vec3 lodColour;
  varying vec3 vNormal;
  void main() {
    vec3 n = normalize(vNormal);
    float light = 0.35 + 0.65 * max(dot(n, normalize(vec3(0.4, 0.9, 0.3))), 0.0);
    vec3 c = mode == 0 ? (n * 0.5 + 0.5) * (0.75 + 0.25 * light) : lodColour * light;
    gl_FragColor = vec4(c, 1.0);
  }`;

const sectors = new Map();     // "x,y,z" -> { mesh, version, lod, triangles }
const tombstones = new Map();  // "x,y,z" -> removal version
const frusta = new Map();      // camera id -> LineSegments
const stats = { state: 'connecting', sectors: 0, triangles: 0, messages: 0, malformed: 0, stale: 0,
  snapshots: 0, connects: 0, lastVersion: 0 };
window.__occlude = stats;

function material(lod) {
  return new THREE.ShaderMaterial({
    vertexShader, fragmentShader, side: THREE.FrontSide,
    uniforms: { mode: { value: colourMode }, lodColour: { value: new THREE.Color(LOD_COLOURS[lod % LOD_COLOURS.length]) } },
  });
}

function dropSector(k) {
  const s = sectors.get(k);
  if (!s) return;
  scene.remove(s.mesh);
  s.mesh.geometry.dispose();
  s.mesh.material.dispose();
  sectors.delete(k);
}

function applySector(m) {
  const k = m.key.join(',');
  const have = sectors.get(k);
  const dead = tombstones.get(k);
  if ((have && have.version >= m.version) || (dead !== undefined && dead >= m.version)) {
    stats.stale++;
    return;
  }
  tombstones.delete(k);
  dropSector(k);
  const g = new THREE.BufferGeometry();
  g.setAttribute('position', new THREE.BufferAttribute(m.positions, 3));
  g.setAttribute('normal', new THREE.BufferAttribute(m.normals, 3, true));
  g.setIndex(new THREE.BufferAttribute(m.indices, 1));
  g.boundingBox = new THREE.Box3(new THREE.Vector3(...m.boundsMin), new THREE.Vector3(...m.boundsMax));
  g.boundingSphere = g.boundingBox.getBoundingSphere(new THREE.Sphere());
  const mesh = new THREE.Mesh(g, material(m.lod));
  scene.add(mesh);
  sectors.set(k, { mesh, version: m.version, lod: m.lod, triangles: m.indices.length / 3 });
  if (m.lod > 0 && !coarseSeen) { coarseSeen = true; modeLabel(); }
}

function removeSector(m) {
  const k = m.key.join(',');
  const have = sectors.get(k);
  if (have && have.version >= m.version) { stats.stale++; return; }
  dropSector(k);
  tombstones.set(k, m.version);
}

let showFrusta = params.get('frusta') !== 'off';
const FRUSTUM_COLOURS = [0xff9f43, 0x54d1ff, 0xffffff];
function applyCamera(c) {
  let lines = frusta.get(c.id);
  if (!lines) {
    const g = new THREE.BufferGeometry();
    g.setAttribute('position', new THREE.BufferAttribute(new Float32Array(16 * 3), 3));
    lines = new THREE.LineSegments(g, new THREE.LineBasicMaterial({ color: FRUSTUM_COLOURS[Math.min(c.id, 2)] }));
    lines.matrixAutoUpdate = false;
    lines.frustumCulled = false;
    lines.visible = showFrusta;
    scene.add(lines);
    frusta.set(c.id, lines);
  }
  // Apex to the four image corners at depth `far` (OpenCV optical frame), and the rectangle.
  const d = c.far;
  const corner = (u, v) => [((u - c.cx) / c.fx) * d, ((v - c.cy) / c.fy) * d, d];
  const cs = [corner(0, 0), corner(c.width, 0), corner(c.width, c.height), corner(0, c.height)];
  const pts = [];
  for (let i = 0; i < 4; i++) pts.push([0, 0, 0], cs[i], cs[i], cs[(i + 1) % 4]);
  const a = lines.geometry.attributes.position;
  pts.forEach((p, i) => a.setXYZ(i, p[0], p[1], p[2]));
  a.needsUpdate = true;
  lines.matrix.fromArray(c.matrix);
  lines.matrixWorldNeedsUpdate = true;
}

// Connection with reconnect (exponential backoff with jitter) and resynchronisation:
// every connection starts with a full snapshot; sectors missing from it are dropped.
let session = null;
let inSnapshot = false;
let seen = new Set();
let backoff = 250;
function connect() {
  // stats=1: the ingest figures for the stats panel (only `serve --ingest` sends them).
  const url = `${location.protocol === 'https:' ? 'wss' : 'ws'}://${location.host}/ws?stats=1`;
  const ws = new WebSocket(url);
  ws.binaryType = 'arraybuffer';
  stats.state = 'connecting';
  ws.onopen = () => {
    stats.connects++;
    if (token) ws.send(encodeAuth(token));
  };
  ws.onmessage = (ev) => {
    const m = decode(ev.data);
    stats.messages++;
    if (!m) { stats.malformed++; return; }
    switch (m.type) {
      case T.Hello:
        if (session !== null && session !== m.session) {
          // A different server run: nothing we hold is valid.
          for (const k of [...sectors.keys()]) dropSector(k);
          tombstones.clear();
        }
        session = m.session;
        backoff = 250;
        break;
      case T.SnapshotBegin: inSnapshot = true; seen = new Set(); stats.state = 'syncing'; break;
      case T.SectorMesh:
        if (inSnapshot) seen.add(m.key.join(','));
        applySector(m);
        if (m.version > stats.lastVersion) stats.lastVersion = Number(m.version);
        break;
      case T.SectorRemoved: removeSector(m); break;
      case T.CameraPose: applyCamera(m); break;
      case T.ServerStats: showIngest(m.stats); break;
      case T.SnapshotEnd:
        for (const k of [...sectors.keys()]) if (!seen.has(k)) dropSector(k);
        inSnapshot = false;
        stats.snapshots++;
        stats.state = 'live';
        break;
    }
  };
  ws.onclose = (ev) => {
    stats.state = 'down';
    stats.lastClose = `${ev.code} ${ev.reason}`;
    const wait = backoff * (0.75 + 0.5 * Math.random());
    backoff = Math.min(backoff * 2, 5000);
    setTimeout(connect, wait);
  };
}
connect();

// Stats panel for `occlude serve --ingest`: per device the ingest rate (from the change
// of frames received between two stats messages), drops and the last send → mesh latency;
// the engine's tick times and memory.
const ingestEl = document.getElementById('ingest');
let lastIngest = null;
function showIngest(s) {
  if (!s || !Array.isArray(s.devices) || !s.engine) return;
  const dt = lastIngest ? (s.unix_ms - lastIngest.unix_ms) / 1000 : 0;
  const before = new Map((lastIngest ? lastIngest.devices : []).map((d) => [d.camera_id, d]));
  const rows = s.devices.map((d) => {
    const prev = before.get(d.camera_id);
    const rate = prev && dt > 0 ? ((d.frames_received - prev.frames_received) / dt).toFixed(1) : '–';
    const lat = d.last_latency_ms == null ? '–' : `${d.last_latency_ms.toFixed(0)} ms`;
    const tr = document.createElement('tr');
    for (const v of [d.name, d.connected ? 'on' : 'off', `${rate}/s`, d.frames_fused, d.frames_dropped, lat]) {
      const td = document.createElement('td');
      td.textContent = String(v);
      tr.appendChild(td);
    }
    return tr;
  });
  const head = document.createElement('tr');
  for (const h of ['device', '', 'in', 'fused', 'dropped', 'latency']) {
    const th = document.createElement('th');
    th.textContent = h;
    head.appendChild(th);
  }
  const table = document.createElement('table');
  table.append(head, ...rows);
  const e = s.engine;
  const engine = document.createElement('div');
  engine.textContent = `tick ${e.last_tick_ms.toFixed(1)} ms (p95 ${e.tick_p95_ms.toFixed(1)}) · ` +
    `${(e.ram_bytes / 1048576).toFixed(0)} MiB`;
  ingestEl.replaceChildren(table, engine);
  ingestEl.hidden = false;
  stats.ingest = s;
  lastIngest = s;
}

// Until a coarse sector arrives, LoD colouring would paint everything in level 0's
// colour, so the button says why instead of looking broken.
let coarseSeen = false;
function modeLabel() {
  const b = document.getElementById('mode');
  if (colourMode === 0) b.textContent = 'colour: normal';
  else b.textContent = coarseSeen ? 'colour: LoD' : 'colour: LoD (every sector is level 0: the server meshes without LoD)';
}
function setMode(mode) {
  colourMode = mode;
  for (const s of sectors.values()) s.mesh.material.uniforms.mode.value = mode;
  modeLabel();
}
function toggleFrusta() {
  showFrusta = !showFrusta;
  for (const f of frusta.values()) f.visible = showFrusta;
  document.getElementById('frusta').textContent = `frustums: ${showFrusta ? 'on' : 'off'}`;
}
document.getElementById('mode').onclick = () => setMode(1 - colourMode);
document.getElementById('frusta').onclick = toggleFrusta;
window.addEventListener('keydown', (e) => {
  if (e.key === 'c' || e.key === 'C') setMode(1 - colourMode);
  if (e.key === 'f' || e.key === 'F') toggleFrusta();
});
setMode(colourMode);
document.getElementById('frusta').textContent = `frustums: ${showFrusta ? 'on' : 'off'}`;

function resize() {
  const w = window.innerWidth, h = window.innerHeight;
  renderer.setSize(w, h, false);
  camera.aspect = w / Math.max(h, 1);
  camera.updateProjectionMatrix();
}
window.addEventListener('resize', resize);
resize();

function frame() {
  requestAnimationFrame(frame);
  controls.update();
  stats.sectors = sectors.size;
  let tris = 0;
  for (const s of sectors.values()) tris += s.triangles;
  stats.triangles = tris;
  statusEl.textContent = stats.state === 'live' ? 'live' : stats.state === 'down' ? 'reconnecting…' : stats.state;
  statusEl.className = stats.state === 'live' ? 'live' : stats.state === 'down' ? 'down' : '';
  countsEl.textContent = `${stats.sectors} sectors · ${tris.toLocaleString()} triangles · ${frusta.size} cameras`;
  renderer.render(scene, camera);
}
frame();
