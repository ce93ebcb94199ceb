// The operator page: the latest jobs (polled), and a 3D view of one job's scan, deformed model and
// support points (camera frame, mm; seen from the camera). No network beyond this service.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/OrbitControls.js';

const COLORS = { ok: 0x22c55e, uncertain: 0xf59e0b, unseen: 0xef4444 };
const state = { selected: null, userPicked: false };
window.batlocView = { job: null, points: 0, rendered: 0 };

const $ = (s) => document.querySelector(s);
const esc = (s) => String(s ?? '').replace(/[&<>"]/g, (c) => ({ '&': '&amp;', '<': '&lt;', '>': '&gt;', '"': '&quot;' }[c]));
const num = (v, d = 2) => (typeof v === 'number' ? v.toFixed(d) : '');

async function getJSON(path) {
  const r = await fetch(path, { credentials: 'same-origin' });
  if (!r.ok) throw new Error(`${path}: ${r.status}`);
  return r.json();
}

// ---------------------------------------------------------------- jobs table
async function refreshJobs() {
  let data;
  try { data = await getJSON('/v1/jobs?limit=30'); } catch (e) { $('#service-status').textContent = 'service unreachable'; return; }
  const s = data.service;
  $('#service-status').textContent = `modules: ${s.modules.join(', ') || 'none'} · queued: ${s.queued}` +
    (s.warm_up_s != null ? ` · kernels ready in ${s.warm_up_s.toFixed(1)} s` : '') +
    (s.streaming ? ' · streaming merge' : '');
  const tb = $('#jobs tbody');
  tb.innerHTML = data.jobs.map((j) => {
    const t = j.timings_s || {};
    const st = j.status || '';
    return `<tr data-job="${esc(j.id)}" class="${j.id === state.selected ? 'selected' : ''}">
      <td>${esc(j.id.slice(0, 8))}</td><td>${esc(j.module)}</td><td class="st-${esc(j.state)}">${esc(j.state)}</td>
      <td class="st-${esc(st)}">${esc(st)}</td><td>${(j.views || []).length}</td>
      <td>${num(t.finish_to_result)}</td><td>${num(t.total)}</td>
      <td class="reasons">${esc((j.reasons || []).join(' '))}</td></tr>`;
  }).join('');
  tb.querySelectorAll('tr').forEach((tr) => tr.addEventListener('click', () => { state.userPicked = true; select(tr.dataset.job); }));
  if (!state.userPicked) {
    const done = data.jobs.find((j) => j.state === 'done');
    if (done && done.id !== state.selected) select(done.id);
  }
}

async function select(id) {
  state.selected = id;
  document.querySelectorAll('#jobs tbody tr').forEach((tr) => tr.classList.toggle('selected', tr.dataset.job === id));
  let scene;
  try { scene = await getJSON(`/v1/jobs/${encodeURIComponent(id)}/scene`); } catch (e) {
    $('#view-msg').textContent = 'this job has no result to show'; $('#view-msg').style.display = '';
    clearScene(); window.batlocView = { job: id, points: 0, rendered: 0 }; $('#points tbody').innerHTML = ''; return;
  }
  $('#points-job').textContent = `(job ${id.slice(0, 8)}, ${scene.status})`;
  $('#points tbody').innerHTML = scene.points.map((p) =>
    `<tr data-point="${esc(p.id)}"><td>${esc(p.id)}</td><td class="st-${esc(p.status)}">${esc(p.status)}</td><td>${num(p.sigma_mm)}</td></tr>`).join('');
  show(id, scene);
}

// ---------------------------------------------------------------- 3D view
const view = $('#view');
let renderer = null;
try {
  renderer = new THREE.WebGLRenderer({ antialias: true, preserveDrawingBuffer: true });
} catch (e) {
  $('#view-msg').textContent = 'this browser has no WebGL: the 3D view is unavailable';
}
const scene3 = new THREE.Scene();
scene3.background = new THREE.Color(0x111827);
const camera = new THREE.PerspectiveCamera(35, 1, 1, 10000);
camera.up.set(0, -1, 0); // camera frame: y down, z forward (OpenCV)
let controls = null;
const group = new THREE.Group();
scene3.add(group);
let spheres = [];

if (renderer) {
  view.appendChild(renderer.domElement);
  controls = new OrbitControls(camera, renderer.domElement);
  controls.addEventListener('change', render);
  new ResizeObserver(resize).observe(view);
  resize();
}

function resize() {
  if (!renderer) return;
  const w = view.clientWidth, h = view.clientHeight;
  renderer.setSize(w, h);
  camera.aspect = w / h;
  camera.updateProjectionMatrix();
  render();
}

function render() {
  if (!renderer) return;
  renderer.render(scene3, camera);
  if (window.batlocView.job) window.batlocView.rendered += 1;
}

function clearScene() {
  for (const o of [...group.children]) { group.remove(o); o.geometry?.dispose(); o.material?.dispose(); }
  spheres = [];
  render();
}

function cloud(points, color, size, opacity) {
  const g = new THREE.BufferGeometry();
  g.setAttribute('position', new THREE.Float32BufferAttribute(points.flat(), 3));
  const m = new THREE.PointsMaterial({ color, size, sizeAttenuation: true, transparent: opacity < 1, opacity });
  return new THREE.Points(g, m);
}

function show(id, scene) {
  clearScene();
  const all = scene.scan.length ? scene.scan : scene.model;
  if (!all.length && !scene.points.length) { $('#view-msg').textContent = 'no clouds for this job'; return; }
  $('#view-msg').style.display = 'none';
  const box = new THREE.Box3();
  for (const p of (all.length ? all : scene.points.map((q) => q.xyz))) box.expandByPoint(new THREE.Vector3(...p));
  const size = box.getSize(new THREE.Vector3()).length();
  const centre = box.getCenter(new THREE.Vector3());
  if (scene.scan.length) group.add(cloud(scene.scan, 0x9ca3af, size / 400, 1.0));
  if (scene.model.length) group.add(cloud(scene.model, 0x60a5fa, size / 500, 0.45));
  const r = Math.max(size / 120, 1.0);
  const geo = new THREE.SphereGeometry(r, 16, 12);
  for (const p of scene.points) {
    const s = new THREE.Mesh(geo, new THREE.MeshBasicMaterial({ color: COLORS[p.status] ?? 0xffffff }));
    s.position.set(...p.xyz);
    s.userData = p;
    group.add(s);
    spheres.push(s);
  }
  // from the real camera (the frame's origin), looking at the module
  const dir = centre.clone().normalize();
  camera.position.copy(centre.clone().sub(dir.multiplyScalar(Math.max(centre.length(), size * 1.6))));
  camera.near = size / 100; camera.far = size * 20 + centre.length();
  camera.updateProjectionMatrix();
  if (controls) { controls.target.copy(centre); controls.update(); }
  window.batlocView = { job: id, points: scene.points.length, rendered: 0 };
  render();
}

// hover: a support point's id, status and sigma
const ray = new THREE.Raycaster();
const tip = $('#tip');
view.addEventListener('pointermove', (ev) => {
  if (!renderer || !spheres.length) return;
  const rect = renderer.domElement.getBoundingClientRect();
  const ndc = new THREE.Vector2(((ev.clientX - rect.left) / rect.width) * 2 - 1, -((ev.clientY - rect.top) / rect.height) * 2 + 1);
  ray.setFromCamera(ndc, camera);
  const hit = ray.intersectObjects(spheres, false)[0];
  if (!hit) { tip.style.display = 'none'; return; }
  const p = hit.object.userData;
  tip.innerHTML = `<b>${esc(p.id)}</b> ${esc(p.status)}<br>σ = ${num(p.sigma_mm)} mm`;
  tip.style.left = `${ev.clientX - rect.left + 12}px`;
  tip.style.top = `${ev.clientY - rect.top + 12}px`;
  tip.style.display = 'block';
});

refreshJobs();
setInterval(refreshJobs, 2000);
