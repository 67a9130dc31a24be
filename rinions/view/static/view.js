// rinions view: every shared-memory channel as the SL default skeleton, live.
//
// The server sends a "hello" (the skeleton: names, parents, rest offsets, metres, SL frame
// +x forward, +y left, +z up), then binary pose messages every frame (float32: count, then per
// channel: channel number, root position offset xyz, the 19 viewer joints' parent-relative
// quaternions x y z w) and JSON "meta" messages a few times a second (UUID, age, rate, status). Forward kinematics
// here is the viewer's and rinions.motion.skeleton's: world rotation W = W_parent * local,
// position P = P_parent + W_parent * offset, root at its rest offset + the channel's position.
// The scene keeps the SL frame (camera up = +z). For tests the page exposes what it drew:
// window.__rinionsJoints[channel] = {names, positions (avatar frame, read back from the
// rendered instance matrices), input}, window.__rinionsStats = {fps, messages, ...}.
import * as THREE from 'three';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';

const COLOURS = { left: 0x4da3ff, right: 0xff6a4d, centre: 0xd8d8d8 };
const COLUMNS = 8, SPACING_Y = 1.1, SPACING_X = 2.4;
const JOINT_RADIUS = 0.03, BONE_RADIUS = 0.016;

const container = document.getElementById('scene');
const tbody = document.querySelector('#channels tbody');
const banner = document.getElementById('banner');
const footer = document.getElementById('footer');
const overlayBox = document.getElementById('overlay');

const params = new URLSearchParams(location.search);
// Antialiasing triples the cost of software WebGL (no GPU): off there unless ?aa=1, on
// elsewhere unless ?aa=0.
function softwareWebGL() {
  const gl = document.createElement('canvas').getContext('webgl2');
  const info = gl && gl.getExtension('WEBGL_debug_renderer_info');
  const name = info ? String(gl.getParameter(info.UNMASKED_RENDERER_WEBGL)) : '';
  gl?.getExtension('WEBGL_lose_context')?.loseContext();
  return /swiftshader|llvmpipe|software/i.test(name);
}
const antialias = params.has('aa') ? params.get('aa') !== '0' : !softwareWebGL();
let renderer;
try {
  renderer = new THREE.WebGLRenderer({ antialias, preserveDrawingBuffer: true });
} catch (exc) {
  banner.textContent = `This browser cannot draw 3D (WebGL is off or missing): ${exc.message}`;
  throw exc;
}
renderer.setPixelRatio(window.devicePixelRatio);
renderer.setSize(container.clientWidth, container.clientHeight);
container.appendChild(renderer.domElement);

const scene = new THREE.Scene();
scene.background = new THREE.Color(0x16181d);
scene.add(new THREE.HemisphereLight(0xffffff, 0x303040, 2.2));
const sun = new THREE.DirectionalLight(0xffffff, 1.6);
sun.position.set(3, 2, 5);
scene.add(sun);
scene.add(floorGrid(10));

// The floor (z = 0): one square with a grid texture, 1 m cells with a fainter half-metre line.
// (Thousands of grid lines cost software WebGL more than all the avatars together.)
function floorGrid(half) {
  const canvas = document.createElement('canvas');
  canvas.width = canvas.height = 256;
  const g = canvas.getContext('2d');
  g.fillStyle = '#16181d';
  g.fillRect(0, 0, 256, 256);
  g.fillStyle = '#22262d';
  g.fillRect(127, 0, 2, 256);
  g.fillRect(0, 127, 256, 2);
  g.fillStyle = '#353a44';
  g.fillRect(0, 0, 256, 3);
  g.fillRect(0, 0, 3, 256);
  const texture = new THREE.CanvasTexture(canvas);
  texture.wrapS = texture.wrapT = THREE.RepeatWrapping;
  texture.repeat.set(2 * half, 2 * half);
  texture.colorSpace = THREE.SRGBColorSpace;
  const floor = new THREE.Mesh(new THREE.PlaneGeometry(2 * half, 2 * half),
    new THREE.MeshBasicMaterial({ map: texture })); // PlaneGeometry lies in XY: the SL floor
  floor.position.set(-half / 2, 0, 0);
  return floor;
}

const camera = new THREE.PerspectiveCamera(45, container.clientWidth / container.clientHeight, 0.05, 200);
camera.up.set(0, 0, 1);
const controls = new OrbitControls(camera, renderer.domElement);
controls.enableDamping = true;
let userMoved = false;
controls.addEventListener('start', () => { userMoved = true; });
controls.addEventListener('change', () => { needsRender = true; });
renderer.domElement.addEventListener('dblclick', () => { userMoved = false; fitCamera(); });

// Few triangles: software WebGL (no GPU) draws 22 avatars of these at a usable rate.
const jointGeometry = new THREE.IcosahedronGeometry(JOINT_RADIUS, 1);
const boneGeometry = new THREE.CylinderGeometry(BONE_RADIUS, BONE_RADIUS, 1, 6, 1, true); // along +y

let skeleton = null; // from the hello message
const avatars = new Map(); // channel -> Avatar
let latest = null, latestSeq = 0, appliedSeq = 0, messages = 0; // latest: decoded poses
let meta = null; // the latest "meta" message
let appliedFrames = 0; // pose messages drawn (a slow page skips some)
let renders = 0, needsRender = true;
let applyMs = 0, renderMs = 0; // time spent posing and in render() (WebGL calls), summed
const POSE_FLOATS = 80;
let connected = false;
window.__rinionsJoints = {};
window.__rinionsView = { THREE, scene, camera, controls, renderer }; // for debugging in the console
window.__rinionsStats = { fps: 0, frames: 0, messages: 0, channels: 0, connected: false };

function side(name) {
  if (name.includes('Left')) return 'left';
  if (name.includes('Right')) return 'right';
  return 'centre';
}

// Every avatar's joints and bones live in two instanced meshes shared by all channels: three
// draw calls for the whole scene (software WebGL pays dearly per draw call).
const MAX_AVATARS = 22;
const jointMaterial = new THREE.MeshLambertMaterial({ color: 0xffffff });
const boneMaterial = new THREE.MeshLambertMaterial({ color: 0xffffff });
const HIDDEN_FADE = 0.62; // a channel the viewer does not show: its colours faded into the background
let jointsMesh = null, bonesMesh = null;
const labels = document.createElement('div');
labels.id = 'labels';
container.appendChild(labels);

function setSkeleton(s, viewerJoints) {
  const drawn = [];
  for (const j of s.order) if (j === s.root || s.parents[j] >= 0) drawn.push(j);
  const bones = drawn.filter((j) => s.parents[j] >= 0);
  skeleton = {
    ...s,
    drawn,
    bones,
    viewerJoints,
    offsets: s.offsets.map((o) => new THREE.Vector3(o[0], o[1], o[2])),
  };
  for (const avatar of avatars.values()) avatar.dispose();
  avatars.clear();
  for (const mesh of [jointsMesh, bonesMesh]) if (mesh) { scene.remove(mesh); mesh.dispose(); }
  jointsMesh = new THREE.InstancedMesh(jointGeometry, jointMaterial, MAX_AVATARS * drawn.length);
  bonesMesh = new THREE.InstancedMesh(boneGeometry, boneMaterial, MAX_AVATARS * bones.length);
  for (const mesh of [jointsMesh, bonesMesh]) {
    mesh.instanceMatrix.setUsage(THREE.DynamicDrawUsage);
    mesh.frustumCulled = false;
    mesh.count = 0;
    mesh.setColorAt(0, new THREE.Color()); // allocates the colour buffer
    scene.add(mesh);
  }
}

const background = new THREE.Color(0x16181d);
const _m = new THREE.Matrix4(), _v = new THREE.Vector3(), _w = new THREE.Vector3();
const _q = new THREE.Quaternion(), _one = new THREE.Vector3(1, 1, 1), _scale = new THREE.Vector3();
const _yAxis = new THREE.Vector3(0, 1, 0), _colour = new THREE.Color();

class Avatar {
  constructor(channel) {
    this.channel = channel;
    this.offset = new THREE.Vector3(); // where the layout puts it
    this.slot = 0; // its place in the instanced meshes
    this.hidden = false;
    this.label = document.createElement('div');
    this.label.className = 'label';
    labels.appendChild(this.label);
    this.labelText = null;
    this.worldPos = skeleton.names.map(() => new THREE.Vector3());
    this.worldRot = skeleton.names.map(() => new THREE.Quaternion());
    this.local = skeleton.names.map(() => new THREE.Quaternion());
  }

  setLabel(text, hidden) {
    this.hidden = hidden;
    if (text + hidden === this.labelText) return;
    this.labelText = text + hidden;
    this.label.textContent = text;
    this.label.classList.toggle('hidden', hidden);
  }

  // Forward kinematics of one channel, in the avatar's own frame (SL frame, metres).
  pose(ch) {
    const s = skeleton;
    for (const q of this.local) q.identity();
    s.viewerJoints.forEach((j, k) => {
      const q = this.local[j].set(ch.rot[4 * k], ch.rot[4 * k + 1], ch.rot[4 * k + 2], ch.rot[4 * k + 3]);
      if (!(q.lengthSq() > 0)) q.identity(); else q.normalize(); // all-zero (never written): identity
    });
    for (const j of s.order) {
      const p = s.parents[j];
      if (p < 0) {
        this.worldRot[j].copy(this.local[j]);
        this.worldPos[j].copy(s.offsets[s.root]).add(_v.set(ch.root[0], ch.root[1], ch.root[2]));
        continue;
      }
      this.worldRot[j].multiplyQuaternions(this.worldRot[p], this.local[j]);
      this.worldPos[j].copy(s.offsets[j]).applyQuaternion(this.worldRot[p]).add(this.worldPos[p]);
    }
    this.input = { root: ch.root, rot: ch.rot };
  }

  // Its joints and bones into the shared instanced meshes, at its slot and layout offset.
  write(slot) {
    const s = skeleton;
    this.slot = slot;
    const fade = this.hidden ? HIDDEN_FADE : 0;
    let base = slot * s.drawn.length;
    s.drawn.forEach((j, i) => {
      _w.copy(this.worldPos[j]).add(this.offset);
      jointsMesh.setMatrixAt(base + i, _m.compose(_w, this.worldRot[j], _one));
      jointsMesh.setColorAt(base + i, _colour.setHex(COLOURS[side(s.names[j])]).lerp(background, fade));
    });
    base = slot * s.bones.length;
    s.bones.forEach((j, i) => {
      const a = this.worldPos[s.parents[j]], b = this.worldPos[j];
      _v.subVectors(b, a);
      const length = _v.length();
      _w.addVectors(a, b).multiplyScalar(0.5).add(this.offset);
      _q.setFromUnitVectors(_yAxis, length > 0 ? _v.divideScalar(length) : _yAxis);
      _scale.set(1, Math.max(length, 1e-6), 1);
      bonesMesh.setMatrixAt(base + i, _m.compose(_w, _q, _scale));
      bonesMesh.setColorAt(base + i, _colour.setHex(COLOURS[side(s.names[j])]).lerp(background, fade));
    });
  }

  // The label above the head, in CSS pixels over the canvas.
  placeLabel(width, height) {
    _v.copy(this.worldPos[skeleton.names.indexOf('mHead')]).add(this.offset);
    _v.z += 0.24;
    _v.project(camera);
    const visible = _v.z < 1 && Math.abs(_v.x) < 1.2 && Math.abs(_v.y) < 1.2;
    this.label.style.display = visible ? '' : 'none';
    this.label.style.left = `${((_v.x + 1) / 2) * width}px`;
    this.label.style.top = `${((1 - _v.y) / 2) * height}px`;
  }

  // What was drawn: joint centres read back from the rendered instance matrices, in the
  // avatar's frame, and where the avatar is on the page (CSS pixels).
  drawnJoints() {
    const s = skeleton, base = this.slot * s.drawn.length;
    const rect = renderer.domElement.getBoundingClientRect();
    let x0 = Infinity, y0 = Infinity, x1 = -Infinity, y1 = -Infinity;
    const positions = s.drawn.map((j, i) => {
      jointsMesh.getMatrixAt(base + i, _m);
      _w.setFromMatrixPosition(_m);
      _v.copy(_w).project(camera);
      const x = rect.left + ((_v.x + 1) / 2) * rect.width, y = rect.top + ((1 - _v.y) / 2) * rect.height;
      x0 = Math.min(x0, x); x1 = Math.max(x1, x); y0 = Math.min(y0, y); y1 = Math.max(y1, y);
      _w.sub(this.offset);
      return [_w.x, _w.y, _w.z];
    });
    const screen = { x: x0, y: y0, width: x1 - x0, height: y1 - y0 };
    return { names: s.drawn.map((j) => s.names[j]), positions, input: this.input, screen };
  }

  dispose() {
    this.label.remove();
  }
}

// Writes every avatar into the instanced meshes, in channel order.
function drawAll() {
  if (!jointsMesh) return;
  const order = [...avatars.values()].sort((a, b) => a.channel - b.channel);
  order.forEach((avatar, slot) => avatar.write(slot));
  jointsMesh.count = order.length * skeleton.drawn.length;
  bonesMesh.count = order.length * skeleton.bones.length;
  for (const mesh of [jointsMesh, bonesMesh]) {
    mesh.instanceMatrix.needsUpdate = true;
    mesh.instanceColor.needsUpdate = true;
  }
}

function layout(channels) {
  const overlay = overlayBox.checked;
  const n = channels.length, cols = Math.min(COLUMNS, Math.max(n, 1));
  channels.forEach((ch, i) => {
    const avatar = avatars.get(ch.channel);
    if (overlay) { avatar.offset.set(0, 0, 0); return; }
    const col = i % cols, row = Math.floor(i / cols);
    avatar.offset.set(-row * SPACING_X, (col - (cols - 1) / 2) * SPACING_Y, 0);
  });
}

function fitCamera() {
  const n = overlayBox.checked ? 1 : Math.max(avatars.size, 1);
  const cols = Math.min(COLUMNS, n), rows = Math.ceil(n / cols);
  const width = cols * SPACING_Y, depth = (rows - 1) * SPACING_X;
  const halfFov = Math.tan(THREE.MathUtils.degToRad(camera.fov / 2));
  const across = (width / 2 + 0.4) / (halfFov * Math.min(camera.aspect, 1.6)); // all columns in view
  const distance = Math.max(3.2, 1.1 * across + depth * 0.6);
  const target = new THREE.Vector3(-depth / 2, 0, 0.95);
  const lift = rows > 1 ? 0.5 : 0.18; // several rows: look down on them so they do not hide each other
  camera.position.set(target.x + distance, target.y + distance * 0.3, 1.3 + distance * lift);
  controls.target.copy(target);
  controls.update();
}

function fmt(value, digits, unit) {
  return value === null || value === undefined ? '–' : `${value.toFixed(digits)}${unit}`;
}

function updateTable(frame) {
  const rows = frame.channels.map((ch) => {
    const st = ch.status || {};
    const tr = document.createElement('tr');
    tr.dataset.channel = String(ch.channel);
    if (!ch.visible) tr.className = 'hidden';
    const cells = [
      String(ch.channel),
      ch.uuid,
      fmt(ch.age_s, 2, ' s'),
      fmt(ch.rate_hz, 0, ' Hz'),
      fmt(st.delay_ms, 0, ' ms'),
      fmt(st.jitter_ms, 1, ' ms'),
      st.drops === null || st.drops === undefined ? '–' : String(st.drops),
    ];
    cells.forEach((text, k) => {
      const td = document.createElement('td');
      td.textContent = text;
      if (k === 1) {
        td.className = 'uuid';
        if (ch.hidden) {
          const note = document.createElement('div');
          note.className = 'note';
          note.textContent = ch.hidden;
          td.appendChild(note);
        }
      }
      tr.appendChild(td);
    });
    return tr;
  });
  tbody.replaceChildren(...rows);
  let text = '';
  if (!connected) text = 'Disconnected from rinions view: retrying…';
  else if (frame.error) text = `Cannot read shared memory: ${frame.error}`;
  else if (!frame.running) text = `No Rinions is running: no channel in use in shared memory (prefix '${frame.prefix}').`;
  banner.textContent = text;
  const source = frame.status_source;
  footer.textContent = `prefix '${frame.prefix}' · status channel ${source.state} (${source.path}) · ${window.__rinionsStats.fps.toFixed(0)} fps`;
}

function decodePoses(buffer) {
  const f = new Float32Array(buffer);
  const channels = [];
  for (let k = 0; k < f[0]; k++) {
    const base = 1 + k * POSE_FLOATS;
    channels.push({
      channel: f[base],
      root: Array.from(f.subarray(base + 1, base + 4)),
      rot: Array.from(f.subarray(base + 4, base + POSE_FLOATS)),
    });
  }
  return { channels };
}

function applyFrame(frame) {
  const seen = new Set();
  let changed = false;
  const info = new Map((meta ? meta.channels : []).map((c) => [c.channel, c]));
  for (const ch of frame.channels) {
    seen.add(ch.channel);
    let avatar = avatars.get(ch.channel);
    if (!avatar) { avatar = new Avatar(ch.channel); avatars.set(ch.channel, avatar); changed = true; }
    avatar.pose(ch);
    const about = info.get(ch.channel);
    avatar.setLabel(`ch ${ch.channel}`, about !== undefined && !about.visible);
  }
  for (const [channel, avatar] of avatars) {
    if (!seen.has(channel)) { avatar.dispose(); avatars.delete(channel); changed = true; }
  }
  if (changed || frame.channels.length !== window.__rinionsStats.channels) layout(frame.channels);
  if (changed && !userMoved) fitCamera();
  drawAll();
  window.__rinionsStats.channels = frame.channels.length;
}

overlayBox.addEventListener('change', () => {
  if (latest) layout(latest.channels);
  drawAll();
  if (!userMoved) fitCamera();
  needsRender = true;
});

let lastTable = 0;
const fpsWindow = [];
function animate(now) {
  requestAnimationFrame(animate);
  let dirty = controls.update() || needsRender; // drawn only when something changed
  if (latest && skeleton && appliedSeq !== latestSeq) {
    const t0 = performance.now();
    applyFrame(latest);
    applyMs += performance.now() - t0;
    appliedSeq = latestSeq;
    appliedFrames += 1;
    dirty = true;
  }
  if (dirty) {
    const t0 = performance.now();
    renderer.render(scene, camera);
    renderMs += performance.now() - t0;
    renders += 1;
    const joints = {};
    const width = container.clientWidth, height = container.clientHeight;
    for (const [channel, avatar] of avatars) {
      joints[channel] = avatar.drawnJoints();
      avatar.placeLabel(width, height);
    }
    window.__rinionsJoints = joints;
  }
  needsRender = false;
  fpsWindow.push(now);
  while (fpsWindow.length && now - fpsWindow[0] > 1000) fpsWindow.shift();
  const stats = window.__rinionsStats;
  stats.fps = fpsWindow.length > 1 ? (1000 * (fpsWindow.length - 1)) / (now - fpsWindow[0]) : 0;
  stats.frames += 1; // animation frames
  stats.renders = renders;
  stats.apply_ms = applyMs;
  stats.render_ms = renderMs;
  stats.messages = messages;
  stats.applied = appliedFrames;
  stats.connected = connected;
  if (meta && now - lastTable > 250) { updateTable(meta); lastTable = now; }
}

function connect() {
  const ws = new WebSocket(`ws://${location.host}/ws`);
  ws.binaryType = 'arraybuffer';
  ws.onopen = () => { connected = true; };
  ws.onmessage = (event) => {
    if (typeof event.data !== 'string') {
      latest = decodePoses(event.data);
      latestSeq += 1;
      messages += 1;
      return;
    }
    const message = JSON.parse(event.data);
    if (message.type === 'hello') setSkeleton(message.skeleton, message.viewer_joints);
    else if (message.type === 'meta') { meta = message; window.__rinionsMeta = message; lastTable = -Infinity; }
  };
  ws.onclose = () => {
    const was = connected;
    connected = false;
    if (meta || was) updateTable(meta || { channels: [], prefix: '?', status_source: { state: '?', path: '' } });
    else banner.textContent = 'Disconnected from rinions view: retrying…';
    setTimeout(connect, 1000);
  };
}

window.addEventListener('resize', () => {
  camera.aspect = container.clientWidth / container.clientHeight;
  camera.updateProjectionMatrix();
  renderer.setSize(container.clientWidth, container.clientHeight);
  if (!userMoved) fitCamera();
  needsRender = true;
});

fitCamera();
connect();
requestAnimationFrame(animate);
