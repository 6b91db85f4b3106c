// The wavetex browser viewer: a dataset drawn by the GLSL sampler in WebGL2 (an ES module,
// served by the server at /v1/viewer/viewer.js; wavetex.server.viewer describes the page).
//
//   open(canvas, datasetUrl, options) -> Promise<Viewer>
//
// The server's viewer.json gives the shaders (the sampler's one generator, GLSL ES 3.00),
// the scales, base texture sizes, display mapping and the bytes of every level prefix; the
// page fetches the prefixes (blobs/NAME?levels=L: cached by the browser's HTTP cache under
// their strong ETags), coarse levels first, uploads each blob byte for byte as the texture
// the sampler reads (as wavetex.client.textures does) and draws the view at the finest
// level loaded. A view is a region (x0, y0, x1, y1, normalized, texture order: x = the last
// array axis, y = the one before, row 0 at the top) of the slice at `leading` (3D/4D);
// the wheel zooms about the cursor, a drag pans, and a view that shows a finer level
// fetches it: the whole level prefix for an overview, only the region plan's node runs
// (Range requests of what is not loaded yet) for a close-up. `viewer.state` says what was fetched and whether the view has converged
// (every level it shows loaded and drawn); `viewer.pixels()` reads the canvas back (RGBA,
// row 0 at the top).

const TYPES = { "<f4": "FLOAT", "<f2": "HALF_FLOAT", "|i1": "BYTE", "|u1": "UNSIGNED_BYTE", "<u4": "UNSIGNED_INT" };
const ARRAYS = { "<f4": Float32Array, "<f2": Uint16Array, "|i1": Int8Array, "|u1": Uint8Array, "<u4": Uint32Array };
const FORMATS = ["RED", "RG", "RGB", "RGBA"];
const INTEGER_FORMATS = ["RED_INTEGER", "RG_INTEGER", "RGB_INTEGER", "RGBA_INTEGER"];

// The finest level a (width, height) view of region shows (wavetex.client.streaming.quad_level).
export function quadLevel(m, size, region) {
  const [x0, y0, x1, y1] = region;
  let r = ((x1 - x0) * m.shape[m.shape.length - 1]) / size[0];
  if (m.shape.length > 1) r = Math.max(r, ((y1 - y0) * m.shape[m.shape.length - 2]) / size[1]);
  let steps = 0;
  while (2 ** steps < r) steps += 1; // ceil(log2 r), exactly
  return Math.min(Math.max(m.levels - steps, 0), m.levels);
}

function compile(gl, kind, source) {
  const shader = gl.createShader(kind);
  gl.shaderSource(shader, source);
  gl.compileShader(shader);
  if (!gl.getShaderParameter(shader, gl.COMPILE_STATUS)) {
    throw new Error(`shader: ${gl.getShaderInfoLog(shader)}`);
  }
  return shader;
}

function link(gl, vertex, fragment) {
  const program = gl.createProgram();
  gl.attachShader(program, compile(gl, gl.VERTEX_SHADER, vertex));
  gl.attachShader(program, compile(gl, gl.FRAGMENT_SHADER, fragment));
  gl.linkProgram(program);
  if (!gl.getProgramParameter(program, gl.LINK_STATUS)) {
    throw new Error(`program: ${gl.getProgramInfoLog(program)}`);
  }
  return program;
}

// A texture of size [w, h, d] from the bytes of `data` (rows of w texels, row 0 first).
function texture(gl, target, spec, size, data) {
  const integer = spec.gl_internal_format.endsWith("I");
  const format = gl[(integer ? INTEGER_FORMATS : FORMATS)[spec.components - 1]];
  const type = gl[TYPES[spec.dtype]];
  const Array = ARRAYS[spec.dtype];
  const texels = new Array(data.buffer, data.byteOffset, data.byteLength / Array.BYTES_PER_ELEMENT);
  const t = gl.createTexture();
  gl.bindTexture(target, t);
  gl.texParameteri(target, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
  gl.texParameteri(target, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
  gl.texParameteri(target, gl.TEXTURE_MAX_LEVEL, 0);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  const internal = gl[spec.gl_internal_format];
  const [w, h, d] = size;
  if (target === gl.TEXTURE_3D) gl.texImage3D(target, 0, internal, w, h, d, 0, format, type, texels);
  else gl.texImage2D(target, 0, internal, w, h, 0, format, type, texels);
  return t;
}

function emptyBytes(spec, texels) {
  return new Uint8Array(texels * spec.components * ARRAYS[spec.dtype].BYTES_PER_ELEMENT);
}

export class Viewer {
  constructor(canvas, url, dataset, doc, options) {
    this.canvas = canvas;
    this.url = url;
    this.m = dataset.manifest;
    this.doc = doc;
    this.gl = canvas.getContext("webgl2", { preserveDrawingBuffer: true, premultipliedAlpha: false, antialias: false });
    if (!this.gl) throw new Error("this browser has no WebGL2");
    const m = this.m;
    this.region = options.region || [0, 0, 1, 1];
    this.leading = options.leading || new Array(Math.max(m.shape.length - 2, 0)).fill(0.5);
    this.fixedLevel = options.level ?? null;
    this.state = { converged: false, level: -1, loaded: -1, fetched: 0, requests: 0, capped: false };
    this.blobs = {}; // name -> Uint8Array [0, prefix size): the bytes loaded, zeros elsewhere
    this.have = {}; // name -> the loaded [start, end) ranges, merged
    this.textures = null;
    this.program = link(this.gl, doc.vertex, doc.fragment);
    this.vao = this.gl.createVertexArray();
    this.onchange = options.onchange || (() => {});
  }

  // The level the current view shows: the view's, at most the finest whose textures fit.
  viewLevel() {
    const want = this.fixedLevel ?? quadLevel(this.m, [this.canvas.width, this.canvas.height], this.region);
    this.state.capped = want > this.doc.max_level;
    return Math.min(want, this.doc.max_level);
  }

  // The bytes [0, size) of blob `name` as a buffer (grown, kept), and its loaded ranges.
  buffer(name, size) {
    const old = this.blobs[name];
    if (!old || old.byteLength < size) {
      const grown = new Uint8Array(size);
      if (old) grown.set(old);
      this.blobs[name] = grown;
      this.have[name] = this.have[name] || [];
    }
    return this.blobs[name];
  }

  loaded(name, start, end) {
    const merged = [];
    for (const [a, b] of [...this.have[name], [start, end]].sort((x, y) => x[0] - y[0])) {
      const last = merged[merged.length - 1];
      if (last && a <= last[1]) last[1] = Math.max(last[1], b);
      else merged.push([a, b]);
    }
    this.have[name] = merged;
  }

  // The parts of [start, end) of blob `name` not loaded yet.
  missing(name, start, end) {
    const out = [];
    let at = start;
    for (const [a, b] of this.have[name] || []) {
      if (b <= at) continue;
      if (a >= end) break;
      if (a > at) out.push([at, a]);
      at = Math.max(at, b);
    }
    if (at < end) out.push([at, end]);
    return out;
  }

  async fetchRange(name, start, end, whole) {
    const headers = whole ? {} : { Range: `bytes=${start}-${end - 1}` };
    const query = whole ? `?levels=${whole}` : "";
    const r = await fetch(`${this.url}/blobs/${name}${query}`, { headers });
    if (!r.ok) throw new Error(`${name}: HTTP ${r.status}`);
    const bytes = new Uint8Array(await r.arrayBuffer());
    if (bytes.byteLength !== end - start) throw new Error(`${name}: ${bytes.byteLength} bytes, expected ${end - start}`);
    this.state.fetched += bytes.byteLength;
    this.state.requests += 1;
    this.buffer(name, end).set(bytes, start);
    this.loaded(name, start, end);
  }

  // Every byte of the level prefix (the overview: what the Python client uploads).
  async fetchPrefix(level) {
    for (const [name, nbytes] of Object.entries(this.doc.prefix[level])) {
      if (!nbytes || !this.missing(name, 0, nbytes).length) continue;
      await this.fetchRange(name, 0, nbytes, level);
    }
    this.upload(level);
  }

  // Only the nodes under the view's region (the server's region plan), as the Python
  // client streams a close-up: one Range request per missing run.
  async fetchPlan(level) {
    const q = new URLSearchParams({ level: String(level), region: this.region.map((v) => Math.min(Math.max(v, 0), 1)).join(",") });
    if (this.leading.length) q.set("leading", this.leading.join(","));
    const r = await fetch(`${this.url}/plan?${q}`);
    if (!r.ok) throw new Error(`plan: HTTP ${r.status}`);
    const plan = await r.json();
    for (const [name, blob] of Object.entries(plan.blobs)) {
      this.buffer(name, blob.size);
      for (const [a, b] of blob.ranges) {
        for (const [start, end] of this.missing(name, a, b)) await this.fetchRange(name, start, end, 0);
      }
    }
    this.upload(level);
  }

  // A close-up: a region small enough that its plan is worth a request (a quarter of the
  // extent or less along the shown axes), past the base levels.
  closeUp(level) {
    const [x0, y0, x1, y1] = this.region;
    return level > this.m.base_levels && (x1 - x0) * (y1 - y0) <= 0.25;
  }

  upload(level) {
    const gl = this.gl;
    const m = this.m;
    if (this.textures) for (const t of this.textures.all) gl.deleteTexture(t);
    const target = m.shape.length === 3 ? gl.TEXTURE_3D : gl.TEXTURE_2D;
    const prefix = this.doc.prefix[level];
    const base = [];
    const bspec = m.blobs.base;
    const bbytes = this.blobs.base;
    for (let lv = 0; lv <= m.base_levels; lv += 1) {
      const size = this.doc.base_textures[lv];
      const [start, end] = bspec.level_ranges[lv];
      const data = bbytes && end <= bbytes.byteLength ? bbytes.subarray(start, end) : emptyBytes(bspec, size[0] * size[1] * size[2]);
      base.push(texture(gl, target, bspec, size, data));
    }
    const node = (name) => {
      const spec = m.blobs[name];
      const row = spec.width * spec.components * ARRAYS[spec.dtype].BYTES_PER_ELEMENT;
      const bytes = prefix[name] && this.blobs[name] ? this.blobs[name].subarray(0, prefix[name]) : emptyBytes(spec, spec.width);
      return texture(gl, gl.TEXTURE_2D, spec, [spec.width, Math.max(bytes.byteLength / row, 1), 1], bytes);
    };
    const children = node("children");
    const coeffs = m.coeff_textures.map((t) => node(t[0])); // [blob, first, components, levels]
    // format 5: the 4-bit fine levels' textures (usampler2D wt_fine, R8UI..RGBA8UI)
    const fine = (m.fine_textures || []).map((t) => node(t[0]));
    this.textures = { base, children, coeffs, fine, all: [...base, children, ...coeffs, ...fine] };
    this.state.loaded = level;
  }

  draw() {
    const gl = this.gl;
    const m = this.m;
    const p = this.program;
    const [w, h] = [this.canvas.width, this.canvas.height];
    const level = Math.min(this.viewLevel(), this.state.loaded);
    gl.viewport(0, 0, w, h);
    gl.clearColor(0, 0, 0, 0);
    gl.clear(gl.COLOR_BUFFER_BIT);
    gl.useProgram(p);
    const t = this.textures;
    const target = m.shape.length === 3 ? gl.TEXTURE_3D : gl.TEXTURE_2D;
    const units = [...t.base.map((x) => [target, x]), [gl.TEXTURE_2D, t.children], ...[...t.coeffs, ...t.fine].map((x) => [gl.TEXTURE_2D, x])];
    units.forEach(([tg, tex], i) => {
      gl.activeTexture(gl.TEXTURE0 + i);
      gl.bindTexture(tg, tex);
    });
    const b = t.base.length;
    const uniform = (name) => gl.getUniformLocation(p, name);
    gl.uniform1iv(uniform("wt_base"), t.base.map((_, i) => i));
    const ch = uniform("wt_children");
    if (ch) gl.uniform1i(ch, b);
    const co = uniform("wt_coeffs");
    if (co) gl.uniform1iv(co, t.coeffs.map((_, i) => b + 1 + i));
    const fi = uniform("wt_fine");
    if (fi) gl.uniform1iv(fi, t.fine.map((_, i) => b + 1 + t.coeffs.length + i));
    const sc = uniform("wt_scales");
    if (sc && this.doc.scales.length) gl.uniform4fv(sc, new Float32Array(this.doc.scales));
    const [x0, y0, x1, y1] = this.region;
    const scale = [w / (x1 - x0), h / (y1 - y0)];
    gl.uniform2f(uniform("wt_quad_size"), scale[0], scale[1]);
    gl.uniform2f(uniform("wt_quad_offset"), x0 * scale[0], y0 * scale[1]);
    const zw = [...this.leading].reverse().concat([0, 0]).slice(0, 2);
    gl.uniform2f(uniform("wt_quad_zw"), zw[0], zw[1]);
    gl.uniform1i(uniform("wt_quad_level"), level);
    gl.uniform1f(uniform("wt_canvas_height"), h);
    const d = this.doc.display;
    for (const [name, value] of [["wt_lo", d.lo], ["wt_hi", d.hi], ["wt_exposure", d.exposure], ["wt_alpha_peak", d.alpha_peak], ["wt_log_scale", d.log_scale]]) {
      gl.uniform1f(uniform(name), value);
    }
    gl.uniform1i(uniform("wt_log"), d.log ? 1 : 0);
    gl.uniform1i(uniform("wt_srgb"), d.srgb ? 1 : 0);
    gl.bindVertexArray(this.vao);
    gl.drawArrays(gl.TRIANGLE_STRIP, 0, 4);
    gl.finish();
    this.state.level = level;
  }

  // Fetch and draw coarse to fine until the view's level is loaded and drawn.
  async refine() {
    this.state.converged = false;
    const m = this.m;
    const target = this.viewLevel();
    const steps = [...new Set([Math.min(m.base_levels, target), Math.max(Math.min(m.base_levels, target), target - 3), target])];
    for (const level of steps) {
      const close = level === target && this.closeUp(level);
      if (level <= this.state.loaded && !close) continue;
      await (close ? this.fetchPlan(level) : this.fetchPrefix(level));
      this.draw();
      this.onchange(this);
    }
    this.draw();
    this.state.converged = true;
    this.onchange(this);
  }

  setRegion(region) {
    this.region = region;
    return this.refine();
  }

  // The canvas, RGBA8, row 0 at the top.
  pixels() {
    const gl = this.gl;
    const [w, h] = [this.canvas.width, this.canvas.height];
    const out = new Uint8Array(w * h * 4);
    gl.readPixels(0, 0, w, h, gl.RGBA, gl.UNSIGNED_BYTE, out);
    const flipped = new Uint8Array(out.length);
    for (let y = 0; y < h; y += 1) flipped.set(out.subarray((h - 1 - y) * w * 4, (h - y) * w * 4), y * w * 4);
    return flipped;
  }

  // Wheel zoom about the cursor and drag to pan.
  interact() {
    const c = this.canvas;
    let drag = null;
    const at = (e) => {
      const r = c.getBoundingClientRect();
      return [(e.clientX - r.left) / r.width, (e.clientY - r.top) / r.height];
    };
    c.addEventListener("wheel", (e) => {
      e.preventDefault();
      const [fx, fy] = at(e);
      const [x0, y0, x1, y1] = this.region;
      const k = e.deltaY > 0 ? 1.25 : 0.8;
      const cx = x0 + fx * (x1 - x0);
      const cy = y0 + fy * (y1 - y0);
      this.setRegion([cx - (cx - x0) * k, cy - (cy - y0) * k, cx + (x1 - cx) * k, cy + (y1 - cy) * k]);
    }, { passive: false });
    c.addEventListener("pointerdown", (e) => { drag = [at(e), this.region]; });
    c.addEventListener("pointerup", () => { // fetch what the panned view lacks
      if (drag) this.refine();
      drag = null;
    });
    c.addEventListener("pointermove", (e) => {
      if (!drag) return;
      const [[sx, sy], [x0, y0, x1, y1]] = drag;
      const [fx, fy] = at(e);
      const dx = (sx - fx) * (x1 - x0);
      const dy = (sy - fy) * (y1 - y0);
      this.region = [x0 + dx, y0 + dy, x1 + dx, y1 + dy];
      this.draw();
    });
    c.addEventListener("pointerleave", () => { drag = null; });
  }
}

// Open the dataset at `url` (.../v1/datasets/ID) in `canvas` and draw it, coarse first.
export async function open(canvas, url, options = {}) {
  const query = new URLSearchParams();
  for (const key of ["filter", "window", "exposure"]) if (options[key] != null) query.set(key, options[key]);
  const [dataset, doc] = await Promise.all([
    fetch(url).then((r) => r.json()),
    fetch(`${url}/viewer.json?${query}`).then(async (r) => {
      const body = await r.json();
      if (!r.ok) throw new Error(body.error ? body.error.message : `HTTP ${r.status}`);
      return body;
    }),
  ]);
  if (doc.too_wide.length) {
    throw new Error(`textures wider than WebGL's ${doc.max_texture}: ${doc.too_wide.join(", ")} (encode with a smaller --max-width)`);
  }
  const viewer = new Viewer(canvas, url, dataset, doc, options);
  await viewer.refine();
  return viewer;
}
