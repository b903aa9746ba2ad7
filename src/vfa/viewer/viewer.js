// VFA viewer: plays animation.glb (one morph target per frame) in sync with preview.mp4.
// Plain script (no modules): three.js comes from the bundled global VFA_THREE; the settings
// from the JSON block #vfa-config that `vfa animate` / `vfa view` write into viewer.html.
//
// URL parameters (for tests and screenshots): ?frame=N (or ?t=SECONDS: frame floor(t * fps))
// shows that frame still, with no controls (canvas only, at the retarget camera's size, or
// &size=PX square); &unlit=1 draws the bare texture (no light);
// &heat=1 starts with the error heat map on; &wire=1 with the wireframe; &yaw=DEG turns the view.
// When the page is ready it sets document.title to "vfa-ready" (or "vfa-error: ...") and writes
// a JSON status into #status.
(function () {
  "use strict";
  const T3 = window.VFA_THREE;
  const cfg = JSON.parse(document.getElementById("vfa-config").textContent);
  const q = new URLSearchParams(location.search);
  const still = q.has("frame") || q.has("t");
  const statusEl = document.getElementById("status");
  const status = { ready: false, three: T3.REVISION, fps: cfg.fps, frames: cfg.frames };

  function report(extra) {
    Object.assign(status, extra || {});
    statusEl.textContent = JSON.stringify(status);
  }
  function fail(msg) {
    report({ error: msg });
    document.title = "vfa-error: " + msg;
    const e = document.getElementById("message");
    e.textContent = msg;
    e.style.display = "block";
  }
  if (location.protocol === "file:") {
    fail("open this page through a web server: run `vfa view " + (cfg.out_dir || "OUT_DIR") + "`");
    return;
  }

  // ---------------------------------------------------------------- renderer, camera, scene
  const canvas = document.getElementById("view");
  const cam = cfg.camera;
  let width = cam.width, height = cam.height;
  if (still && q.has("size")) { width = height = parseInt(q.get("size"), 10); }
  if (still) {
    document.body.classList.add("still");
  } else {
    const box = document.getElementById("stage").getBoundingClientRect();
    width = Math.max(256, Math.floor(Math.min(box.width, window.innerHeight - 24)));
    height = width;
  }
  const renderer = new T3.WebGLRenderer({ canvas: canvas, antialias: !still, preserveDrawingBuffer: true });
  renderer.setPixelRatio(still ? 1 : window.devicePixelRatio || 1);
  renderer.setSize(width, height, !still ? true : false);
  renderer.toneMapping = T3.NoToneMapping;
  renderer.outputColorSpace = T3.SRGBColorSpace;
  const scene = new T3.Scene();
  scene.background = new T3.Color(still ? 0x000000 : 0x202124);
  const camera = new T3.PerspectiveCamera(cam.fov_deg, width / height, cam.near, cam.far);
  camera.position.fromArray(cam.position);
  camera.up.fromArray(cam.up);
  camera.lookAt(new T3.Vector3().fromArray(cam.target));
  if (q.has("yaw")) {  // turn the opening view about the up axis through the target (degrees)
    const tgt = new T3.Vector3().fromArray(cam.target), up = new T3.Vector3().fromArray(cam.up).normalize();
    camera.position.sub(tgt).applyAxisAngle(up, parseFloat(q.get("yaw")) * Math.PI / 180).add(tgt);
    camera.lookAt(tgt);
  }
  const unlit = q.get("unlit") === "1";
  if (!unlit) {
    scene.add(new T3.HemisphereLight(0xffffff, 0x404040, 1.2));
    const key = new T3.DirectionalLight(0xffffff, 1.6);
    key.position.fromArray(cam.light);
    scene.add(key);
  }
  let controls = null;
  if (!still) {
    window.addEventListener("resize", function () {
      const box = document.getElementById("stage").getBoundingClientRect();
      const w = Math.max(256, Math.floor(Math.min(box.width, window.innerHeight - 24)));
      renderer.setSize(w, w, true);
    });
    controls = new T3.OrbitControls(camera, canvas);
    controls.target.fromArray(cam.target);
    controls.update();
  }

  // ---------------------------------------------------------------- state
  const video = document.getElementById("video");
  const scrub = document.getElementById("scrub");
  const label = document.getElementById("label");
  const playBtn = document.getElementById("play");
  const wireBox = document.getElementById("wire");
  const heatBox = document.getElementById("heat");
  let mesh = null, baseMaterial = null, heatMaterial = null;
  let heatAttr = null, ownColor = null;  // the heat map's colours; the glb's own COLOR_0 (or null)
  let frame = -1, playing = false, clock0 = 0, clockFrame0 = 0;
  let hasVideo = false;
  let welded = null;  // normals recomputed per frame on the welded mesh (seam copies share one)
  let errors = null;  // Float32Array (frames_error, vertices) in mm, or null
  let vertexMap = null;  // the glb's appended seam copies -> the user's vertices (mesh extras)

  function nFrames() { return mesh ? mesh.morphTargetInfluences.length : cfg.frames; }

  function weld(geometry) {
    // group vertices at the same rest position (the glb splits vertices at UV seams)
    const p = geometry.attributes.position.array, n = p.length / 3;
    const key = new Map(), group = new Int32Array(n);
    for (let i = 0; i < n; i++) {
      const k = p[3 * i] + "," + p[3 * i + 1] + "," + p[3 * i + 2];
      let g = key.get(k);
      if (g === undefined) { g = key.size; key.set(k, g); }
      group[i] = g;
    }
    return { group: group, n: key.size, acc: new Float32Array(3 * key.size), pos: new Float32Array(3 * n) };
  }

  function recomputeNormals(f) {
    if (!welded) return;
    const geo = mesh.geometry, base = geo.attributes.position.array;
    const d = geo.morphAttributes.position[f].array, P = welded.pos, A = welded.acc, G = welded.group;
    for (let i = 0; i < P.length; i++) P[i] = base[i] + d[i];
    A.fill(0);
    const idx = geo.index.array;
    for (let t = 0; t < idx.length; t += 3) {
      const a = 3 * idx[t], b = 3 * idx[t + 1], c = 3 * idx[t + 2];
      const ux = P[b] - P[a], uy = P[b + 1] - P[a + 1], uz = P[b + 2] - P[a + 2];
      const vx = P[c] - P[a], vy = P[c + 1] - P[a + 1], vz = P[c + 2] - P[a + 2];
      const nx = uy * vz - uz * vy, ny = uz * vx - ux * vz, nz = ux * vy - uy * vx;
      for (const v of [idx[t], idx[t + 1], idx[t + 2]]) {
        const g = 3 * G[v];
        A[g] += nx; A[g + 1] += ny; A[g + 2] += nz;
      }
    }
    const N = geo.attributes.normal.array;
    for (let v = 0; v < G.length; v++) {
      const g = 3 * G[v], x = A[g], y = A[g + 1], z = A[g + 2];
      const l = Math.hypot(x, y, z);
      if (l > 0) { N[3 * v] = x / l; N[3 * v + 1] = y / l; N[3 * v + 2] = z / l; }
    }
    geo.attributes.normal.needsUpdate = true;
  }

  function heatColor(e, vmax, out, o) {
    // 0 -> blue, vmax/2 -> green, vmax -> red (turbo-like, 3 stops)
    const x = Math.min(Math.max(e / vmax, 0), 1);
    out[o] = Math.min(1, Math.max(0, 2 * x - 0.5) * 1.5);
    out[o + 1] = 1 - Math.abs(2 * x - 1);
    out[o + 2] = Math.min(1, Math.max(0, 1 - 2 * x) * 1.5);
  }

  function applyHeat(f) {
    if (!errors || !heatBox.checked) return;
    const geo = mesh.geometry, col = heatAttr.array;
    const n = geo.attributes.position.count, src = vertexMap.source, Vs = vertexMap.n;
    const ff = Math.min(f, errors.frames - 1), row = ff * errors.vertices;
    for (let v = 0; v < n; v++) {
      const s = v < Vs ? v : src[v - Vs];
      heatColor(errors.data[row + s], errors.vmax_mm, col, 3 * v);
    }
    heatAttr.needsUpdate = true;
  }

  function setFrame(f) {
    f = Math.max(0, Math.min(nFrames() - 1, f | 0));
    if (f === frame) return;
    const w = mesh.morphTargetInfluences;
    if (frame >= 0) w[frame] = 0; else w.fill(0);
    w[f] = 1;
    frame = f;
    recomputeNormals(f);
    applyHeat(f);
    scrub.value = String(f);
    const shown = cfg.frames_total > nFrames() ? " (the glb holds the first " + nFrames() + " of " +
      cfg.frames_total + " frames)" : "";
    label.textContent = "frame " + f + " / " + (nFrames() - 1) + "  " + (f / cfg.fps).toFixed(3) + " s" + shown;
    report({ frame: f });
  }

  function frameAt(time) { return Math.floor(time * cfg.fps + 1e-4); }

  function play(on) {
    playing = on;
    playBtn.textContent = on ? "pause" : "play";
    if (hasVideo) {
      if (on) {
        if (frame >= nFrames() - 1) video.currentTime = 0;
        video.play().catch(function () {});
      } else video.pause();
    } else {
      if (on && frame >= nFrames() - 1) setFrame(0);
      clock0 = performance.now(); clockFrame0 = Math.max(frame, 0);
    }
  }

  function seek(f) {
    play(false);
    setFrame(f);
    if (hasVideo) video.currentTime = (frame + 0.5) / cfg.fps;
  }

  function tick() {
    if (playing) {
      let f;
      if (hasVideo) {
        f = frameAt(video.currentTime);
        if (video.ended) play(false);
      } else {
        f = clockFrame0 + frameAt((performance.now() - clock0) / 1000);
        if (f >= nFrames() - 1) { f = nFrames() - 1; play(false); }
      }
      setFrame(f);
    }
    if (controls) controls.update();
    renderer.render(scene, camera);
    requestAnimationFrame(tick);
  }

  // ---------------------------------------------------------------- loading
  async function loadErrors() {
    try {
      const meta = await fetch("error.json", { cache: "no-store" });
      if (!meta.ok) return null;
      const m = await meta.json();
      const bin = await fetch("error.bin", { cache: "no-store" });
      if (!bin.ok) return null;
      const data = new Float32Array(await bin.arrayBuffer());
      if (data.length !== m.frames * m.vertices) throw new Error("error.bin has the wrong size");
      return { data: data, frames: m.frames, vertices: m.vertices, vmax_mm: m.vmax_mm, mean_mm: m.mean_mm };
    } catch (e) {
      console.warn("no error heat map:", e);
      return null;
    }
  }

  function setupVideo() {
    if (still || !cfg.preview) { video.style.display = "none"; return; }
    video.addEventListener("loadedmetadata", function () { hasVideo = true; });
    video.addEventListener("error", function () { hasVideo = false; video.style.display = "none"; });
    video.addEventListener("seeked", function () { if (!playing) setFrame(frameAt(video.currentTime)); });
    video.src = cfg.preview;
  }

  const loader = new T3.GLTFLoader();
  loader.load(cfg.glb, async function (gltf) {
    gltf.scene.traverse(function (o) { if (o.isMesh && o.morphTargetInfluences && !mesh) mesh = o; });
    if (!mesh) { fail(cfg.glb + " has no mesh with morph targets"); return; }
    scene.add(gltf.scene);
    baseMaterial = mesh.material;
    if (unlit) {
      baseMaterial = new T3.MeshBasicMaterial({ map: mesh.material.map, vertexColors: !!mesh.geometry.attributes.color,
                                                side: T3.DoubleSide });
      mesh.material = baseMaterial;
    }
    const geo = mesh.geometry;
    const ud = Object.assign({}, mesh.parent ? mesh.parent.userData : {}, mesh.userData);
    vertexMap = { n: ud.source_vertices || geo.attributes.position.count, source: ud.vertex_source || [] };
    if (!geo.morphAttributes.normal && geo.attributes.normal) welded = weld(geo);
    errors = await loadErrors();
    if (errors) {
      ownColor = geo.attributes.color || null;
      heatAttr = new T3.BufferAttribute(new Float32Array(3 * geo.attributes.position.count), 3);
      heatMaterial = new T3.MeshStandardMaterial({ vertexColors: true, roughness: 0.8, metalness: 0,
                                                   side: T3.DoubleSide });
      if (unlit) heatMaterial = new T3.MeshBasicMaterial({ vertexColors: true, side: T3.DoubleSide });
      heatBox.disabled = false;
      document.getElementById("legend").textContent = "error vs ground truth: blue 0 - green " +
        (errors.vmax_mm / 2).toFixed(1) + " - red >= " + errors.vmax_mm.toFixed(1) + " mm (mean " +
        errors.mean_mm.toFixed(2) + " mm)";
      heatBox.checked = q.get("heat") === "1";
    } else {
      document.getElementById("heat-label").title = "no ground truth: `vfa view OUT_DIR --truth FILE.npz`";
    }
    scrub.max = String(nFrames() - 1);
    setupVideo();
    function updateMaterial() {
      const heat = heatBox.checked && heatMaterial;
      const m = heat ? heatMaterial : baseMaterial;
      if (heat) geo.setAttribute("color", heatAttr);
      else if (ownColor) geo.setAttribute("color", ownColor);
      else if (geo.attributes.color) geo.deleteAttribute("color");
      m.wireframe = wireBox.checked;
      mesh.material = m;
      const f = frame; frame = -1; setFrame(Math.max(f, 0));
    }
    wireBox.checked = q.get("wire") === "1";
    wireBox.addEventListener("change", updateMaterial);
    heatBox.addEventListener("change", updateMaterial);
    playBtn.addEventListener("click", function () { play(!playing); });
    scrub.addEventListener("input", function () { seek(parseInt(scrub.value, 10)); });
    document.addEventListener("keydown", function (e) {
      if (e.key === " ") { e.preventDefault(); play(!playing); }
      else if (e.key === "ArrowRight") seek(frame + 1);
      else if (e.key === "ArrowLeft") seek(frame - 1);
    });
    setFrame(!still ? 0 : q.has("t") ? frameAt(parseFloat(q.get("t"))) : parseInt(q.get("frame"), 10));
    updateMaterial();
    renderer.render(scene, camera);
    report({
      ready: true, morphTargets: nFrames(), vertices: geo.attributes.position.count,
      textured: !!(mesh.material.map || baseMaterial.map), heatmap: !!errors,
      extras: gltf.userData || null, normals: welded ? "recomputed per frame" : "from the file",
    });
    // two frames so that the drawing buffer holds the final picture before "ready"
    requestAnimationFrame(function () {
      renderer.render(scene, camera);
      requestAnimationFrame(function () { document.title = "vfa-ready"; tick(); });
    });
  }, undefined, function (err) { fail("cannot load " + cfg.glb + ": " + (err && err.message || err)); });
})();
