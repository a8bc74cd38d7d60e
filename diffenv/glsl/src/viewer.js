// The viewer page's script (diffenv.glsl.viewer_html). The page defines CFG (its configuration, JSON)
// and check.js's checkPrograms and report before it.
const canvas = document.getElementById('c');
if (CFG.snapshot) document.body.classList.add('snapshot');

// ---- small vector helpers (double precision in JS) ----
const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const mul = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const norm = a => Math.sqrt(dot(a, a));
function rotate(v, axis, ang) {  // Rodrigues, unit axis
  const c = Math.cos(ang), s = Math.sin(ang), k = axis;
  const kxv = [k[1] * v[2] - k[2] * v[1], k[2] * v[0] - k[0] * v[2], k[0] * v[1] - k[1] * v[0]];
  return add(add(mul(v, c), mul(kxv, s)), mul(k, dot(k, v) * (1 - c)));
}

// ---- camera: exactly the scene's at yaw = pitch = 0, zoom = 1; orbit rotates the whole frame ----
const cam0 = CFG.camera;
const E0 = cam0.eye, R0 = cam0.basis[0], U0 = cam0.basis[1], B0 = cam0.basis[2];
let pivot = E0;
if (CFG.object.center) {
  const along = dot(sub(CFG.object.center, E0), mul(B0, -1));
  pivot = sub(E0, mul(B0, along > 0 ? along : norm(sub(CFG.object.center, E0)) || 1));
}
const view = {yaw: 0, pitch: 0, zoom: 1};
function currentCamera() {
  const rot = v => rotate(rotate(v, R0, view.pitch), U0, view.yaw);
  const off = mul(rot(sub(E0, pivot)), view.zoom);
  return {eye: add(pivot, off), r: rot(R0), u: rot(U0), b: rot(B0)};
}

// ---- state: the model and every model's parameters ----
const state = {model: CFG.model, params: JSON.parse(JSON.stringify(CFG.models)), interfaces: CFG.interfaces, tir: CFG.tir};
function resetParams() { state.params = JSON.parse(JSON.stringify(CFG.models)); state.interfaces = CFG.interfaces; state.tir = CFG.tir; }

function fail(msg) {
  document.getElementById('err').textContent = msg;
  report({status: 'error', error: msg});
  throw new Error(msg);
}

const gl = canvas.getContext('webgl2',
  {antialias: false, preserveDrawingBuffer: true, alpha: false, premultipliedAlpha: false, depth: true});
if (!gl) fail('WebGL2 is not available in this browser');

function compile(vs, fs) {
  const mk = (type, src) => {
    const s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) fail('shader compile error: ' + gl.getShaderInfoLog(s));
    return s;
  };
  const p = gl.createProgram();
  gl.attachShader(p, mk(gl.VERTEX_SHADER, vs));
  gl.attachShader(p, mk(gl.FRAGMENT_SHADER, fs));
  gl.linkProgram(p);
  if (!gl.getProgramParameter(p, gl.LINK_STATUS)) fail('program link error: ' + gl.getProgramInfoLog(p));
  const loc = {};
  const n = gl.getProgramParameter(p, gl.ACTIVE_UNIFORMS);
  for (let i = 0; i < n; ++i) { const name = gl.getActiveUniform(p, i).name; loc[name] = gl.getUniformLocation(p, name); }
  return {p, loc};
}

function setUniforms(prog, cam, W, H) {
  const L = prog.loc, P = state.params, m = state.model;
  gl.useProgram(prog.p);
  const f1 = (n, v) => { if (L[n]) gl.uniform1f(L[n], v); };
  const i1 = (n, v) => { if (L[n]) gl.uniform1i(L[n], v); };
  const v3 = (n, v) => { if (L[n]) { const a = Array.isArray(v) ? v : [v, v, v]; gl.uniform3f(L[n], a[0], a[1], a[2]); } };
  i1('env', 0);
  if (L.resolution) gl.uniform2f(L.resolution, W, H);
  v3('cam_eye', cam.eye); v3('cam_right', cam.r); v3('cam_up', cam.u); v3('cam_back', cam.b);
  f1('tan_half_fov', cam0.tan_half_fov);
  i1('model', CFG.codes[m]);
  const ref = (m === 'glass' || m === 'fresnel' || m === 'dispersion' || m === 'dielectric') ? P[m] : P.fresnel;
  v3('eta_ratio', ref.eta); i1('eta_rgb', Array.isArray(ref.eta) ? 1 : 0);
  const fr = (m === 'fresnel' || m === 'dispersion') ? P[m] : P.fresnel;
  f1('fresnel_bias', fr.bias); f1('fresnel_scale', fr.scale); f1('fresnel_power', fr.power);
  const g = P.glossy;
  f1('glossy_weight', g.w); v3('ambient', g.ambient); v3('diffuse', g.diffuse); v3('specular', g.specular); f1('shininess', g.shininess);
  i1('interfaces', state.interfaces); i1('tir_black', state.tir === 'black' ? 1 : 0); i1('exit_fresnel', CFG.exit === 'fresnel' ? 1 : 0);
}

function viewProjection(cam, aspect) {
  // gluLookAt view (rows r, u, b) and gluPerspective(fov_y, aspect, near, far), column-major.
  const c = CFG.object.center || [0, 0, 0], rad = CFG.object.radius || 1;
  const dist = norm(sub(c, cam.eye));
  const near = Math.max(dist - 1.5 * rad, 1e-3 * rad), far = dist + 1.5 * rad;
  const f = 1 / cam0.tan_half_fov;
  const Pm = [f / aspect, 0, 0, 0, 0, f, 0, 0, 0, 0, (far + near) / (near - far), -1, 0, 0, 2 * far * near / (near - far), 0];
  const r = cam.r, u = cam.u, b = cam.b, e = cam.eye;
  const V = [r[0], u[0], b[0], 0, r[1], u[1], b[1], 0, r[2], u[2], b[2], 0, -dot(r, e), -dot(u, e), -dot(b, e), 1];
  const out = new Float32Array(16);
  for (let i = 0; i < 4; ++i) for (let j = 0; j < 4; ++j) {
    let s = 0;
    for (let k = 0; k < 4; ++k) s += Pm[k * 4 + i] * V[j * 4 + k];
    out[j * 4 + i] = s;
  }
  return out;
}

let raycast = null, meshProg = null, meshVao = null, emptyVao = null;

function draw(W, H) {
  if (canvas.width !== W || canvas.height !== H) { canvas.width = W; canvas.height = H; }
  gl.viewport(0, 0, W, H);
  const cam = currentCamera();
  gl.activeTexture(gl.TEXTURE0);
  gl.disable(gl.DEPTH_TEST);
  setUniforms(raycast, cam, W, H);
  if (raycast.loc.show_object) gl.uniform1i(raycast.loc.show_object, CFG.mesh ? 0 : 1);
  gl.bindVertexArray(emptyVao);
  gl.drawArrays(gl.TRIANGLES, 0, 3);
  if (CFG.mesh && state.model !== 'skybox') {
    gl.enable(gl.DEPTH_TEST);
    gl.depthFunc(gl.LESS);
    gl.clear(gl.DEPTH_BUFFER_BIT);
    setUniforms(meshProg, cam, W, H);
    gl.uniformMatrix4fv(meshProg.loc.view_projection, false, viewProjection(cam, W / H));
    gl.bindVertexArray(meshVao);
    gl.drawArrays(gl.TRIANGLES, 0, CFG.mesh.count);
  }
  gl.bindVertexArray(null);
}

function setup() {
  const imgs = [0, 1, 2, 3, 4, 5].map(i => document.getElementById('face' + i));
  for (const im of imgs) if (!im.complete || !im.naturalWidth) fail('cannot decode cube-map face ' + im.id);
  const tex = gl.createTexture();
  gl.activeTexture(gl.TEXTURE0);
  gl.bindTexture(gl.TEXTURE_CUBE_MAP, tex);
  // Faces as stored, top row first: no flips, no premultiplication, no colour conversion.
  gl.pixelStorei(gl.UNPACK_PREMULTIPLY_ALPHA_WEBGL, false);
  gl.pixelStorei(gl.UNPACK_COLORSPACE_CONVERSION_WEBGL, gl.NONE);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  for (let i = 0; i < 6; ++i) {
    gl.pixelStorei(gl.UNPACK_FLIP_Y_WEBGL, i === CFG.flip_face);  // flip_face: a test control only
    gl.texImage2D(gl.TEXTURE_CUBE_MAP_POSITIVE_X + i, 0, gl.RGBA8, gl.RGBA, gl.UNSIGNED_BYTE, imgs[i]);
  }
  gl.pixelStorei(gl.UNPACK_FLIP_Y_WEBGL, false);
  gl.texParameteri(gl.TEXTURE_CUBE_MAP, gl.TEXTURE_MIN_FILTER, gl[CFG.filter]);
  gl.texParameteri(gl.TEXTURE_CUBE_MAP, gl.TEXTURE_MAG_FILTER, CFG.filter === 'NEAREST' ? gl.NEAREST : gl.LINEAR);
  gl.texParameteri(gl.TEXTURE_CUBE_MAP, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
  gl.texParameteri(gl.TEXTURE_CUBE_MAP, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
  gl.texParameteri(gl.TEXTURE_CUBE_MAP, gl.TEXTURE_WRAP_R, gl.CLAMP_TO_EDGE);
  if (CFG.filter === 'LINEAR_MIPMAP_LINEAR') gl.generateMipmap(gl.TEXTURE_CUBE_MAP);
  raycast = compile(CFG.programs.raycast[0], CFG.programs.raycast[1]);
  emptyVao = gl.createVertexArray();
  if (CFG.mesh) {
    meshProg = compile(CFG.mesh.vert, CFG.mesh.frag);
    const bin = atob(CFG.mesh.data);
    const bytes = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; ++i) bytes[i] = bin.charCodeAt(i);
    meshVao = gl.createVertexArray();
    gl.bindVertexArray(meshVao);
    const buf = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, buf);
    gl.bufferData(gl.ARRAY_BUFFER, bytes, gl.STATIC_DRAW);
    for (let a = 0; a < 7; ++a) { gl.enableVertexAttribArray(a); gl.vertexAttribPointer(a, 3, gl.FLOAT, false, 84, 12 * a); }
    gl.bindVertexArray(null);
  }
}

// ---- the interactive page ----
const fmt = v => (Array.isArray(v) ? v.map(x => x.toFixed(3)).join(', ') : (+v).toFixed(3));
const LABELS = {eta: 'eta_ratio', bias: 'fresnel_bias', scale: 'fresnel_scale', power: 'fresnel_power', w: 'glossy weight w',
                ambient: 'ambient', diffuse: 'diffuse', specular: 'specular', shininess: 'shininess'};
let pending = false;
function redraw() {
  if (pending) return;
  pending = true;
  requestAnimationFrame(() => {
    pending = false;
    const dpr = window.devicePixelRatio || 1;
    draw(Math.max(1, Math.round(canvas.clientWidth * dpr)), Math.max(1, Math.round(canvas.clientHeight * dpr)));
  });
}
function el(tag, attrs, parent, text) {
  const e = document.createElement(tag);
  for (const k in attrs) e.setAttribute(k, attrs[k]);
  if (text !== undefined) e.textContent = text;
  if (parent) parent.appendChild(e);
  return e;
}
function buildPanel() {
  const panel = document.getElementById('panel');
  panel.innerHTML = '';
  el('h1', {}, panel, 'diffenv viewer');
  el('div', {class: 'src'}, panel,
     (CFG.source ? CFG.source + ' \u00b7 ' : '') + CFG.object.kind.toLowerCase() + ' \u00b7 fitted/scene model: ' + CFG.model);
  const lm = el('label', {}, panel, 'model ');
  const sel = el('select', {}, lm);
  for (const m of Object.keys(CFG.codes)) { const o = el('option', {value: m}, sel, m); if (m === state.model) o.selected = true; }
  sel.onchange = () => { state.model = sel.value; buildPanel(); redraw(); };
  const P = state.params[state.model];
  for (const k of Object.keys(P)) {
    const vals = Array.isArray(P[k]) ? P[k] : [P[k]];
    const names = Array.isArray(P[k]) ? ['r', 'g', 'b'] : [''];
    const lab = el('label', {}, panel, LABELS[k] || k);
    if (state.model === CFG.model && CFG.stderr && CFG.stderr[k] != null)
      el('span', {class: 'fit'}, lab, '  (fitted ' + fmt(CFG.fitted[k]) + ' \u00b1 ' + fmt(CFG.stderr[k]) + ')');
    const [lo, hi, st] = CFG.ranges[k];
    vals.forEach((v, i) => {
      const row = el('div', {class: 'row'}, panel);
      if (names[i]) el('b', {}, row, names[i]);
      const s = el('input', {type: 'range', min: lo, max: hi, step: st, value: v}, row);
      const out = el('span', {}, row, (+v).toFixed(3));
      s.oninput = () => {
        const x = parseFloat(s.value);
        if (Array.isArray(P[k])) P[k][i] = x; else P[k] = x;
        out.textContent = x.toFixed(3);
        redraw();
      };
    });
  }
  if (['glass', 'fresnel', 'dispersion', 'dielectric'].includes(state.model)) {
    const lt = el('label', {}, panel, 'total internal reflection ');
    const ts = el('select', {}, lt);
    for (const t of ['reflect', 'black']) { const o = el('option', {value: t}, ts, t); if (t === state.tir) o.selected = true; }
    ts.onchange = () => { state.tir = ts.value; redraw(); };
    if (CFG.object.closed) {
      const li = el('label', {}, panel);
      const cb = el('input', {type: 'checkbox'}, li);
      cb.checked = state.interfaces === 2;
      li.appendChild(document.createTextNode(' two interfaces (enter and leave)'));
      cb.onchange = () => { state.interfaces = cb.checked ? 2 : 1; redraw(); };
    }
  }
  const br = el('div', {class: 'row'}, panel);
  el('button', {}, br, 'reset view').onclick = () => { view.yaw = 0; view.pitch = 0; view.zoom = 1; redraw(); };
  el('button', {}, br, 'reset values').onclick = () => { resetParams(); buildPanel(); redraw(); };
  el('div', {class: 'src'}, panel, 'cube map: ' + CFG.filter.toLowerCase() + ', seamless (WebGL2)' +
     (CFG.edges === 'clamp' ? '; the scene asks for clamp edges, which WebGL2 cannot do' : ''));
}
function interactive() {
  buildPanel();
  let drag = null;
  canvas.addEventListener('pointerdown', e => {
    drag = [e.clientX, e.clientY];
    canvas.setPointerCapture(e.pointerId);
    canvas.style.cursor = 'grabbing';
  });
  canvas.addEventListener('pointerup', e => { drag = null; canvas.style.cursor = 'grab'; });
  canvas.addEventListener('pointermove', e => {
    if (!drag) return;
    const s = 2 * Math.PI / Math.max(canvas.clientHeight, 1) * 0.5;
    view.yaw -= (e.clientX - drag[0]) * s;
    view.pitch -= (e.clientY - drag[1]) * s;
    view.pitch = Math.max(-1.55, Math.min(1.55, view.pitch));
    drag = [e.clientX, e.clientY];
    redraw();
  });
  canvas.addEventListener('wheel', e => {
    e.preventDefault();
    view.zoom = Math.max(0.05, Math.min(20, view.zoom * Math.exp(e.deltaY * 0.001)));
    redraw();
  }, {passive: false});
  const resetView = () => { view.yaw = 0; view.pitch = 0; view.zoom = 1; redraw(); };
  canvas.addEventListener('dblclick', resetView);
  window.addEventListener('keydown', e => { if (e.key === 'r' || e.key === 'R') resetView(); });
  window.addEventListener('resize', redraw);
  redraw();
  requestAnimationFrame(() => requestAnimationFrame(() => report({status: 'ok', renderer: gl.getParameter(gl.RENDERER)})));
}

// ---- snapshot mode: each requested model at the scene camera, canvas.toDataURL() into the DOM ----
function snapshot() {
  const [W, H] = CFG.size;
  canvas.style.width = W + 'px';
  canvas.style.height = H + 'px';
  const images = {};
  for (const m of CFG.snapshot) {
    state.model = m;
    draw(W, H);
    gl.finish();
    images[m] = canvas.toDataURL('image/png');
  }
  const out = {status: 'ok', renderer: gl.getParameter(gl.RENDERER), size: [W, H], images: images};
  if (CFG.check && Object.keys(CFG.check).length) out.programs = checkPrograms(gl, CFG.check);
  report(out);
}

window.addEventListener('load', () => {
  try {
    setup();
    if (CFG.snapshot) snapshot(); else interactive();
  } catch (e) {
    try { fail(String((e && e.message) || e)); } catch (_) {}
  }
});
