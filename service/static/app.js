/* LLMI3D browser demo (DESIGN sections 3-5): plain JS, no build step.
 *
 * - POST /ground as multipart/form-data (the image file as uploaded + a "request" JSON part);
 * - WebSocket /chat for VQA with streamed answers;
 * - the 3D boxes drawn from the response: edges clipped at the near plane (Z = NEAR) in camera
 *   coordinates, then projected with the response's intrinsics; edges of the faces turned
 *   towards the camera are thick, the hidden ones thin;
 * - a bird's-eye view of the x-z plane with depth ticks.
 * Conventions: camera +x right, +y down, +z forward, metres; pixels from the top-left corner.
 */
(() => {
  "use strict";

  const NEAR = 0.05; // metres
  const PALETTE = ["#00e676", "#ffab00", "#29b6f6", "#ff5252", "#d500f9", "#ffeb3b"];
  // Corner order v0..v7 (DESIGN section 3) and the box's edges and faces over it.
  const EDGES = [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4],
                 [0, 4], [1, 5], [2, 6], [3, 7]];
  const FACES = [[0, 3, 7, 4], [1, 2, 6, 5], [0, 1, 5, 4], [3, 2, 6, 7], [0, 1, 2, 3], [4, 5, 6, 7]];
  const FOOTPRINT = [0, 1, 5, 4]; // the y- face: its x-z outline is the box seen from above

  const $ = (id) => document.getElementById(id);
  const el = {
    stage: $("stage"), dropzone: $("dropzone"), fileInput: $("file-input"),
    text: $("text-input"), task: $("task"), groundBtn: $("ground-btn"), status: $("status"),
    json: $("json-output"), bev: $("bev"), table: $("det-table").querySelector("tbody"),
    timing: $("timing"), imageInfo: $("image-info"), promptInfo: $("prompt-info"),
    apiKey: $("api-key"), serverStatus: $("server-status"), camHelp: $("cam-help"),
    fovFields: $("fov-fields"), intrinsicsFields: $("intrinsics-fields"),
    chatLog: $("chat-log"), chatForm: $("chat-form"), chatInput: $("chat-input"),
    chatSend: $("chat-send"), chatStop: $("chat-stop"), chatState: $("chat-state"),
  };

  const state = {
    file: null,          // the File as uploaded
    dataUrl: null,       // the same bytes as a data URL, for the chat's session.update
    image: null,         // HTMLImageElement
    tool: "box",
    box: null,           // [x1, y1, x2, y2] image pixels
    point: null,         // [x, y]
    drag: null,          // {x0, y0, x1, y1} while dragging
    cameraMode: "default",
    detections: [],
    camera: null,        // the response's camera {fx, fy, cx, cy, source}
  };

  // ------------------------------------------------------------------ helpers

  const fmt = (x, digits = 2) => (Number.isFinite(x) ? x.toFixed(digits) : "–");
  const short = (text, n = 32) => (text.length > n ? text.slice(0, n - 1) + "…" : text);

  function setStatus(message, kind = "") {
    el.status.textContent = message;
    el.status.className = "status" + (kind ? " " + kind : "");
  }

  function authHeaders() {
    const key = el.apiKey.value.trim();
    return key ? { Authorization: "Bearer " + key } : {};
  }

  function problemMessage(problem, status) {
    if (!problem || typeof problem !== "object") return `HTTP ${status}`;
    let message = `${problem.status || status} ${problem.title || "Error"}`;
    if (problem.detail) message += `: ${problem.detail}`;
    if (Array.isArray(problem.errors) && problem.errors.length) {
      const first = problem.errors.slice(0, 3).map((e) =>
        typeof e === "string" ? e : [(e.loc || []).join("."), e.msg].filter(Boolean).join(": "));
      message += ` (${first.join("; ")})`;
    }
    return message;
  }

  // ------------------------------------------------------------------ camera

  function selectCamera(mode) {
    state.cameraMode = mode;
    document.querySelectorAll("[data-camera]").forEach((b) =>
      b.classList.toggle("active", b.dataset.camera === mode));
    el.fovFields.hidden = mode !== "fov";
    el.intrinsicsFields.hidden = mode !== "intrinsics";
    el.camHelp.textContent = {
      default: "60° horizontal field of view, principal point at the image centre.",
      fov: "Horizontal field of view; principal point at the image centre.",
      intrinsics: "Pixels of the image as uploaded. fy defaults to fx, (cx, cy) to the centre.",
    }[mode];
  }

  /** The request's camera object, or null for the server's default; throws on bad input. */
  function cameraBody() {
    const intrinsics = intrinsicsBody();
    const raw = $("ground-height").value.trim();
    if (raw === "") return intrinsics;
    const height = parseFloat(raw);
    if (!(height > 0)) throw new Error("the camera height must be a positive number of metres");
    // a level camera `height` metres over the ground: the plane Y = height, i.e. -Y + h = 0
    return { ...(intrinsics || {}), ground_plane: [0, -1, 0, height] };
  }

  function intrinsicsBody() {
    if (state.cameraMode === "fov") {
      const fov = parseFloat($("fov").value);
      if (!(fov > 0 && fov < 180)) throw new Error("FOV must be between 0 and 180 degrees");
      return { fov_deg: fov };
    }
    if (state.cameraMode === "intrinsics") {
      const fx = parseFloat($("fx").value);
      if (!(fx > 0)) throw new Error("fx must be a positive number of pixels");
      const num = (id, fallback) => {
        const v = parseFloat($(id).value);
        return Number.isFinite(v) ? v : fallback;
      };
      return {
        fx, fy: num("fy", fx),
        cx: num("cx", state.image.naturalWidth / 2), cy: num("cy", state.image.naturalHeight / 2),
      };
    }
    return null;
  }

  // ------------------------------------------------------------------ image input

  function loadFile(file) {
    if (!file) return;
    if (!file.type.startsWith("image/")) {
      setStatus(`Not an image: ${file.name}`, "error");
      return;
    }
    const reader = new FileReader();
    reader.onload = () => {
      const image = new Image();
      image.onload = () => {
        state.file = file;
        state.dataUrl = reader.result;
        state.image = image;
        state.box = state.point = null;
        state.detections = [];
        state.camera = null;
        chat.imageSent = false;
        el.stage.width = image.naturalWidth;
        el.stage.height = image.naturalHeight;
        el.dropzone.classList.remove("empty");
        el.imageInfo.textContent = `${image.naturalWidth} × ${image.naturalHeight} px`;
        ["fx", "fy", "cx", "cy"].forEach((id) => ($(id).placeholder = ""));
        $("cx").placeholder = fmt(image.naturalWidth / 2, 1);
        $("cy").placeholder = fmt(image.naturalHeight / 2, 1);
        showResponse(null);
        setStatus(`Loaded ${file.name}. Type a caption and press Ground.`);
        render();
      };
      image.onerror = () => setStatus(`Could not decode ${file.name}`, "error");
      image.src = reader.result;
    };
    reader.readAsDataURL(file);
  }

  el.fileInput.addEventListener("change", () => loadFile(el.fileInput.files[0]));
  ["dragenter", "dragover"].forEach((type) =>
    el.dropzone.addEventListener(type, (event) => {
      event.preventDefault();
      el.dropzone.classList.add("dragover");
    }));
  ["dragleave", "drop"].forEach((type) =>
    el.dropzone.addEventListener(type, (event) => {
      event.preventDefault();
      el.dropzone.classList.remove("dragover");
    }));
  el.dropzone.addEventListener("drop", (event) => loadFile(event.dataTransfer.files[0]));

  // ------------------------------------------------------------------ visual prompt

  function imagePoint(event) {
    const rect = el.stage.getBoundingClientRect();
    const x = ((event.clientX - rect.left) / rect.width) * el.stage.width;
    const y = ((event.clientY - rect.top) / rect.height) * el.stage.height;
    return [Math.min(Math.max(x, 0), el.stage.width), Math.min(Math.max(y, 0), el.stage.height)];
  }

  function describePrompt() {
    if (state.box) {
      el.promptInfo.textContent = `Box prompt [${state.box.map((v) => v.toFixed(0)).join(", ")}]`;
    } else if (state.point) {
      el.promptInfo.textContent = `Point prompt (${state.point.map((v) => v.toFixed(0)).join(", ")})`;
    } else {
      el.promptInfo.textContent = "Drag to draw a box, or click with Point. Optional.";
    }
  }

  el.stage.addEventListener("pointerdown", (event) => {
    if (!state.image) return;
    const [x, y] = imagePoint(event);
    el.stage.setPointerCapture(event.pointerId);
    state.drag = { x0: x, y0: y, x1: x, y1: y };
  });
  el.stage.addEventListener("pointermove", (event) => {
    if (!state.drag) return;
    [state.drag.x1, state.drag.y1] = imagePoint(event);
    render();
  });
  el.stage.addEventListener("pointerup", (event) => {
    if (!state.drag) return;
    const d = state.drag;
    [d.x1, d.y1] = imagePoint(event);
    state.drag = null;
    const small = Math.abs(d.x1 - d.x0) < 4 && Math.abs(d.y1 - d.y0) < 4;
    if (state.tool === "point" || small) {
      state.point = [d.x1, d.y1];
      state.box = null;
    } else {
      state.box = [Math.min(d.x0, d.x1), Math.min(d.y0, d.y1), Math.max(d.x0, d.x1), Math.max(d.y0, d.y1)];
      state.point = null;
    }
    describePrompt();
    render();
  });

  document.querySelectorAll("[data-tool]").forEach((button) =>
    button.addEventListener("click", () => {
      state.tool = button.dataset.tool;
      document.querySelectorAll("[data-tool]").forEach((b) => b.classList.toggle("active", b === button));
    }));
  $("clear-prompt").addEventListener("click", () => {
    state.box = state.point = null;
    describePrompt();
    render();
  });
  document.querySelectorAll("[data-camera]").forEach((button) =>
    button.addEventListener("click", () => selectCamera(button.dataset.camera)));

  // ------------------------------------------------------------------ 3D box drawing

  function project(p, cam) {
    return [cam.fx * p[0] / p[2] + cam.cx, cam.fy * p[1] / p[2] + cam.cy]; // u = fx X/Z + cx
  }

  function clipNear(a, b) {
    if (a[2] < NEAR && b[2] < NEAR) return null;
    if (a[2] >= NEAR && b[2] >= NEAR) return [a, b];
    const t = (NEAR - a[2]) / (b[2] - a[2]);
    const c = [0, 1, 2].map((i) => a[i] + t * (b[i] - a[i]));
    return a[2] < NEAR ? [c, b] : [a, c];
  }

  function visibleFaces(corners) {
    const mean = (ids) => [0, 1, 2].map((i) => ids.reduce((s, k) => s + corners[k][i], 0) / ids.length);
    const center = mean([0, 1, 2, 3, 4, 5, 6, 7]);
    return FACES.map((face) => {
      const c = mean(face);
      // seen from the origin when the ray to the face centre runs against its outward normal
      return (c[0] - center[0]) * c[0] + (c[1] - center[1]) * c[1] + (c[2] - center[2]) * c[2] < 0;
    });
  }

  // Corners (8, 3) of a detection: from the response, or from its box (chat detections carry
  // none): corner = R . (signs * (L, H, W) / 2) + center.
  const SIGNS = [[-1, -1, -1], [1, -1, -1], [1, 1, -1], [-1, 1, -1],
                 [-1, -1, 1], [1, -1, 1], [1, 1, 1], [-1, 1, 1]];
  function cornersOf(det) {
    if (det.corners_3d) return det.corners_3d;
    const b = det.box_3d, R = b.rotation.matrix;
    const half = [b.size.length / 2, b.size.height / 2, b.size.width / 2];
    return SIGNS.map((s) => {
      const local = [s[0] * half[0], s[1] * half[1], s[2] * half[2]];
      return [0, 1, 2].map((i) => R[i][0] * local[0] + R[i][1] * local[1] + R[i][2] * local[2] + b.center[i]);
    });
  }

  function boxSegments(det, cam) {
    const corners = cornersOf(det);
    const seen = visibleFaces(corners);
    const front = new Set();
    FACES.forEach((face, f) => {
      if (!seen[f]) return;
      face.forEach((a, k) => {
        const b = face[(k + 1) % 4];
        front.add(Math.min(a, b) + "-" + Math.max(a, b));
      });
    });
    const segments = [];
    for (const [i, j] of EDGES) {
      const clipped = clipNear(corners[i], corners[j]);
      if (clipped) {
        segments.push({ p: project(clipped[0], cam), q: project(clipped[1], cam),
                        front: front.has(Math.min(i, j) + "-" + Math.max(i, j)) });
      }
    }
    return segments.sort((s, t) => s.front - t.front); // hidden edges first
  }

  function drawDetections(ctx) {
    if (!state.camera) return;
    const W = el.stage.width, H = el.stage.height;
    const thick = Math.max(2, Math.round(Math.min(W, H) / 180));
    const fontPx = Math.max(12, Math.round(Math.min(W, H) / 24));
    // far to near, so nearer boxes and their labels end up on top
    const order = state.detections.map((det, index) => [det, index]).sort((a, b) => b[0].depth - a[0].depth);
    order.forEach(([det, index]) => {
      const color = PALETTE[index % PALETTE.length];
      const segments = boxSegments(det, state.camera);
      ctx.lineCap = "round";
      for (const s of segments) {
        ctx.beginPath();
        ctx.moveTo(s.p[0], s.p[1]);
        ctx.lineTo(s.q[0], s.q[1]);
        ctx.strokeStyle = color;
        ctx.globalAlpha = s.front ? 1 : 0.55;
        ctx.lineWidth = s.front ? thick : Math.max(1, thick / 2);
        ctx.stroke();
      }
      ctx.globalAlpha = 1;
      if (det.center_2d && det.depth > NEAR) {
        ctx.beginPath();
        ctx.arc(det.center_2d[0], det.center_2d[1], thick + 1, 0, 2 * Math.PI);
        ctx.fillStyle = color;
        ctx.fill();
      }
      const pts = segments.flatMap((s) => [s.p, s.q])
        .filter((p) => p[0] > -W && p[0] < 2 * W && p[1] > -H && p[1] < 2 * H);
      if (!pts.length) return;
      const text = `${short(det.label)}  ${fmt(det.depth, 1)} m`;
      ctx.font = `600 ${fontPx}px system-ui, sans-serif`;
      const pad = Math.round(fontPx * 0.3);
      const tw = ctx.measureText(text).width + 2 * pad, th = fontPx + 2 * pad;
      let x = Math.min(...pts.map((p) => p[0])), y = Math.min(...pts.map((p) => p[1])) - th - 2;
      x = Math.min(Math.max(x, 0), W - tw);
      y = Math.min(Math.max(y, 0), H - th);
      ctx.fillStyle = "rgba(16, 18, 22, 0.78)";
      ctx.fillRect(x, y, tw, th);
      ctx.fillStyle = color;
      ctx.fillRect(x, y, Math.max(3, pad / 1.5), th);
      ctx.fillStyle = "#ffffff";
      ctx.textBaseline = "middle";
      ctx.fillText(text, x + pad + 2, y + th / 2 + 1);
    });
  }

  function drawPrompt(ctx) {
    const W = el.stage.width, H = el.stage.height;
    const lw = Math.max(2, Math.round(Math.min(W, H) / 250));
    ctx.save();
    ctx.lineWidth = lw;
    ctx.strokeStyle = "#ffffff";
    ctx.shadowColor = "rgba(0,0,0,0.6)";
    ctx.shadowBlur = 3;
    const d = state.drag;
    const box = d && state.tool === "box"
      ? [Math.min(d.x0, d.x1), Math.min(d.y0, d.y1), Math.max(d.x0, d.x1), Math.max(d.y0, d.y1)]
      : state.box;
    if (box) {
      ctx.setLineDash([lw * 4, lw * 3]);
      ctx.strokeRect(box[0], box[1], box[2] - box[0], box[3] - box[1]);
    }
    if (state.point && !d) {
      const [x, y] = state.point, r = lw * 5;
      ctx.setLineDash([]);
      ctx.beginPath();
      ctx.arc(x, y, r, 0, 2 * Math.PI);
      ctx.moveTo(x - 2 * r, y); ctx.lineTo(x + 2 * r, y);
      ctx.moveTo(x, y - 2 * r); ctx.lineTo(x, y + 2 * r);
      ctx.stroke();
    }
    ctx.restore();
  }

  function render() {
    const ctx = el.stage.getContext("2d");
    if (!state.image) return;
    ctx.clearRect(0, 0, el.stage.width, el.stage.height);
    ctx.drawImage(state.image, 0, 0);
    drawDetections(ctx);
    drawPrompt(ctx);
    drawBev();
  }

  // ------------------------------------------------------------------ bird's-eye view

  function niceStep(range) {
    const raw = range / 5, base = Math.pow(10, Math.floor(Math.log10(raw)));
    for (const m of [1, 2, 2.5, 5, 10]) if (raw <= m * base) return m * base;
    return 10 * base;
  }

  function drawBev() {
    const canvas = el.bev, ctx = canvas.getContext("2d");
    const W = canvas.width, H = canvas.height, margin = 26;
    ctx.clearRect(0, 0, W, H);
    const far = Math.max(10, ...state.detections.flatMap((d) => cornersOf(d).map((c) => c[2]))) * 1.15;
    const step = niceStep(far), zmax = Math.ceil(far / step) * step;
    const scale = (H - 2 * margin) / zmax;
    const toPx = (x, z) => [W / 2 + x * scale, H - margin - z * scale];

    // depth rings and ticks
    ctx.font = "11px system-ui, sans-serif";
    ctx.textBaseline = "middle";
    for (let z = step; z <= zmax + 1e-9; z += step) {
      const [, y] = toPx(0, z);
      ctx.strokeStyle = "#e6e9ee";
      ctx.lineWidth = 1;
      ctx.beginPath(); ctx.moveTo(margin, y); ctx.lineTo(W - margin, y); ctx.stroke();
      ctx.fillStyle = "#8a93a0";
      ctx.fillText(`${+z.toFixed(1)} m`, 4, y);
    }
    const [ox, oy] = toPx(0, 0);
    ctx.strokeStyle = "#d5d9df";
    ctx.beginPath(); ctx.moveTo(ox, margin); ctx.lineTo(ox, oy); ctx.stroke();

    // field of view wedge from the intrinsics
    const cam = state.camera;
    if (cam && state.image) {
      const left = -Math.atan(cam.cx / cam.fx), right = Math.atan((state.image.naturalWidth - cam.cx) / cam.fx);
      ctx.fillStyle = "rgba(59, 91, 219, 0.06)";
      ctx.strokeStyle = "rgba(59, 91, 219, 0.35)";
      ctx.beginPath();
      ctx.moveTo(ox, oy);
      for (const a of [left, right]) {
        const [x, y] = toPx(Math.tan(a) * zmax, zmax);
        ctx.lineTo(x, y);
      }
      ctx.closePath(); ctx.fill(); ctx.stroke();
    }
    // camera glyph
    ctx.fillStyle = "#3b5bdb";
    ctx.beginPath(); ctx.moveTo(ox, oy - 7); ctx.lineTo(ox - 6, oy + 5); ctx.lineTo(ox + 6, oy + 5); ctx.closePath(); ctx.fill();

    state.detections.forEach((det, index) => {
      const corners = cornersOf(det);
      const color = PALETTE[index % PALETTE.length];
      const pts = FOOTPRINT.map((k) => toPx(corners[k][0], corners[k][2]));
      ctx.beginPath();
      pts.forEach(([x, y], k) => (k ? ctx.lineTo(x, y) : ctx.moveTo(x, y)));
      ctx.closePath();
      ctx.globalAlpha = 0.3; ctx.fillStyle = color; ctx.fill();
      ctx.globalAlpha = 1; ctx.strokeStyle = shade(color); ctx.lineWidth = 2; ctx.stroke();
      // heading: centre -> middle of the +x face (corners 1, 2, 5, 6)
      const c = det.box_3d.center, f = [1, 2, 5, 6].map((k) => corners[k]);
      const [cx, cy] = toPx(c[0], c[2]);
      const [hx, hy] = toPx(f.reduce((s, p) => s + p[0], 0) / 4, f.reduce((s, p) => s + p[2], 0) / 4);
      ctx.beginPath(); ctx.moveTo(cx, cy); ctx.lineTo(hx, hy); ctx.stroke();
      ctx.fillStyle = "#1b1f24";
      ctx.fillText(`${fmt(det.depth, 1)} m`, Math.max(...pts.map((p) => p[0])) + 4, cy);
    });
  }

  function shade(hex) {
    const n = parseInt(hex.slice(1), 16);
    const f = (v) => Math.round(v * 0.7);
    return `rgb(${f(n >> 16)}, ${f((n >> 8) & 255)}, ${f(n & 255)})`;
  }

  // ------------------------------------------------------------------ results panel

  // How a caption's first detection was chosen among its candidates (the response's
  // `resolution`), or why there is none; "" for other prompts.
  function describeResolution(how) {
    if (!how) return "";
    const category = how.category || "object";
    if (how.reason) return ` Not found among ${how.n_candidates} ${category} candidate(s): ${how.reason}`;
    const note = how.note ? ` (${how.note})` : "";
    const box = how.box_2d ? `, fitted to the 2D box (${how.box_2d.map(Math.round).join(", ")}) px` : "";
    return ` Chosen: #1, the ${how.relation} of ${how.n_candidates} ${category} candidate(s)${box}${note}; the others follow.`;
  }

  function showResponse(body) {
    el.json.textContent = body ? JSON.stringify(body, null, 2) : "{}";
    el.table.innerHTML = "";
    if (!state.detections.length) {
      el.table.innerHTML = '<tr class="empty-row"><td colspan="5">No detections yet.</td></tr>';
    }
    state.detections.forEach((det, index) => {
      const row = document.createElement("tr");
      const s = det.box_3d.size, c = det.box_3d.center;
      const cells = [
        `<span class="swatch" style="background:${PALETTE[index % PALETTE.length]}"></span>`,
        "", `${fmt(det.depth, 1)} m`,
        `${fmt(c[0], 1)}, ${fmt(c[1], 1)}, ${fmt(c[2], 1)}`,
        `${fmt(s.length, 1)} × ${fmt(s.width, 1)} × ${fmt(s.height, 1)}`,
      ];
      cells.forEach((html, k) => {
        const td = document.createElement("td");
        if (k === 1) {
          td.textContent = det.label;
          td.title = det.label;
          td.className = "label";
        } else {
          td.innerHTML = html;
        }
        row.appendChild(td);
      });
      el.table.appendChild(row);
    });
    const t = body && body.timing_ms;
    el.timing.textContent = t ? `model ${fmt(t.model, 1)} ms · total ${fmt(t.total, 1)} ms` : "";
  }

  $("copy-json").addEventListener("click", () => navigator.clipboard && navigator.clipboard.writeText(el.json.textContent));

  // ------------------------------------------------------------------ POST /ground

  async function ground() {
    if (!state.file) { setStatus("Open or drop an image first.", "error"); return; }
    const text = el.text.value.trim();
    if (!text) { setStatus("Type a caption or a question.", "error"); el.text.focus(); return; }
    let camera;
    try { camera = cameraBody(); } catch (err) { setStatus(err.message, "error"); return; }
    const request = { prompt: { text }, task: el.task.value, include: ["corners_2d", "corners_3d"] };
    if (state.box) request.prompt.box_2d = state.box.map((v) => +v.toFixed(1));
    if (state.point) request.prompt.point_2d = state.point.map((v) => +v.toFixed(1));
    if (camera) request.camera = camera;
    const form = new FormData();
    form.append("image", state.file, state.file.name);
    form.append("request", JSON.stringify(request));

    el.groundBtn.disabled = true;
    setStatus("Grounding…");
    const started = performance.now();
    try {
      const response = await fetch("ground", { method: "POST", body: form, headers: authHeaders() });
      const body = await response.json().catch(() => null);
      if (!response.ok) {
        setStatus(problemMessage(body, response.status), "error");
        return;
      }
      state.detections = body.detections || [];
      state.camera = body.camera;
      showResponse(body);
      render();
      const n = state.detections.length;
      const answer = body.answer ? ` Answer: ${body.answer}` : "";
      setStatus(`${n} detection${n === 1 ? "" : "s"} in ${fmt(performance.now() - started, 0)} ms · ${body.model} · camera ${body.camera.source}.${answer}${describeResolution(body.resolution)}`, "ok");
    } catch (err) {
      setStatus(`Could not reach the server: ${err.message}`, "error");
    } finally {
      el.groundBtn.disabled = false;
    }
  }

  el.groundBtn.addEventListener("click", ground);
  el.text.addEventListener("keydown", (event) => { if (event.key === "Enter") ground(); });

  // ------------------------------------------------------------------ WebSocket /chat

  const chat = { ws: null, ready: null, imageSent: false, current: null, bubble: null, seq: 0 };

  function setChatState(label, kind) {
    el.chatState.textContent = label;
    el.chatState.className = "pill " + (kind || "pill-muted");
  }

  function chatUrl() {
    const url = new URL("chat", window.location.href);
    url.protocol = url.protocol === "https:" ? "wss:" : "ws:";
    const key = el.apiKey.value.trim();
    if (key) url.searchParams.set("api_key", key);
    return url.toString();
  }

  function addMessage(kind, text) {
    const empty = el.chatLog.querySelector(".chat-empty");
    if (empty) empty.remove();
    const div = document.createElement("div");
    div.className = "msg " + kind;
    div.textContent = text;
    el.chatLog.appendChild(div);
    el.chatLog.scrollTop = el.chatLog.scrollHeight;
    return div;
  }

  function connect() {
    if (chat.ws && chat.ws.readyState <= 1) return chat.ready;
    setChatState("connecting…");
    const ws = new WebSocket(chatUrl());
    chat.ws = ws;
    chat.imageSent = false;
    chat.ready = new Promise((resolve, reject) => {
      ws.onopen = () => setChatState("connected", "pill-ok");
      ws.onmessage = (event) => {
        const frame = JSON.parse(event.data);
        if (frame.type === "session.created") resolve();
        onFrame(frame);
      };
      ws.onerror = () => reject(new Error("WebSocket error"));
      ws.onclose = (event) => {
        const reason = event.reason ? `: ${event.reason}` : "";
        setChatState(event.code === 1008 ? "unauthorized" : "disconnected",
                     event.code === 1000 ? "pill-muted" : "pill-warn");
        if (event.code !== 1000 && event.code !== 1005) addMessage("error", `Connection closed (${event.code}${reason})`);
        reject(new Error(`closed (${event.code})`));
        finishTurn();
        chat.ws = null;
      };
    });
    return chat.ready;
  }

  function send(frame) {
    chat.ws.send(JSON.stringify(frame));
  }

  function nextId() {
    chat.seq += 1;
    return `web-${Date.now().toString(36)}-${chat.seq}`;
  }

  function finishTurn() {
    if (chat.bubble) chat.bubble.classList.remove("streaming");
    chat.current = chat.bubble = null;
    el.chatSend.disabled = false;
    el.chatStop.hidden = true;
  }

  function onFrame(frame) {
    switch (frame.type) {
      case "response.text.delta":
        if (chat.bubble && frame.request_id === chat.current) {
          chat.bubble.firstChild.textContent += frame.delta ?? frame.text ?? "";
          el.chatLog.scrollTop = el.chatLog.scrollHeight;
        }
        break;
      case "response.detection": {
        const det = frame.detection;
        if (!det) break;
        if (frame.camera) state.camera = frame.camera;
        if (state.camera) {
          state.detections = [det];
          showResponse(frame);
          render();
        }
        if (chat.bubble) {
          const note = document.createElement("span");
          note.className = "det";
          note.textContent = `▣ ${short(det.label, 40)} at ${fmt(det.depth, 1)} m`;
          chat.bubble.appendChild(note);
        }
        break;
      }
      case "response.done":
        if (frame.request_id === chat.current) {
          if (frame.status === "cancelled" && chat.bubble) {
            const note = document.createElement("span");
            note.className = "det";
            note.textContent = "cancelled";
            chat.bubble.appendChild(note);
          }
          finishTurn();
        }
        break;
      case "session.updated":
      case "session.created":
        if (frame.camera) state.camera = frame.camera;
        break;
      case "error": {
        const problem = frame.error || frame;
        addMessage("error", problemMessage(problem, problem.status || ""));
        if (!frame.request_id || frame.request_id === chat.current) finishTurn();
        break;
      }
      default:
        break;
    }
  }

  async function ask(text) {
    if (!state.file) { addMessage("error", "Open an image first: the chat is about it."); return; }
    let camera;
    try { camera = cameraBody(); } catch (err) { addMessage("error", err.message); return; }
    try { await connect(); } catch (err) { return; }
    if (!chat.imageSent) {
      const update = { type: "session.update", request_id: nextId(), image: state.dataUrl };
      if (camera) update.camera = camera;
      send(update);
      chat.imageSent = true;
      if (!camera) state.camera = defaultCamera();
      else state.camera = cameraFromBody(camera);
    }
    addMessage("user", text);
    chat.bubble = addMessage("assistant streaming", "");
    chat.bubble.appendChild(document.createTextNode(""));
    chat.current = nextId();
    const message = { type: "chat.message", request_id: chat.current, text };
    if (state.box) message.box_2d = state.box.map((v) => +v.toFixed(1));
    if (state.point) message.point_2d = state.point.map((v) => +v.toFixed(1));
    send(message);
    el.chatSend.disabled = true;
    el.chatStop.hidden = false;
  }

  // The camera the server will use, so a streamed detection can be drawn before any /ground.
  function defaultCamera() {
    const w = state.image.naturalWidth, h = state.image.naturalHeight;
    const f = (w / 2) / Math.tan((60 * Math.PI / 180) / 2);
    return { fx: f, fy: f, cx: w / 2, cy: h / 2, source: "default_fov" };
  }

  function cameraFromBody(camera) {
    if (camera.fov_deg) {
      const w = state.image.naturalWidth, h = state.image.naturalHeight;
      const f = (w / 2) / Math.tan((camera.fov_deg * Math.PI / 180) / 2);
      return { fx: f, fy: f, cx: w / 2, cy: h / 2, source: "fov" };
    }
    return { ...camera, source: "provided" };
  }

  el.chatForm.addEventListener("submit", (event) => {
    event.preventDefault();
    const text = el.chatInput.value.trim();
    if (!text || chat.current) return;
    el.chatInput.value = "";
    ask(text);
  });
  el.chatStop.addEventListener("click", () => {
    if (chat.ws && chat.current) send({ type: "request.cancel", request_id: chat.current });
  });
  $("chat-reset").addEventListener("click", () => {
    if (chat.ws) chat.ws.close(1000);
    chat.ws = null;
    el.chatLog.innerHTML = "";
    addMessage("assistant", "New conversation. Ask away.");
    setChatState("disconnected");
  });
  // A new key or camera needs a new session / image update.
  el.apiKey.addEventListener("change", () => { if (chat.ws) chat.ws.close(1000); });
  document.querySelectorAll("[data-camera], #fov, #fx, #fy, #cx, #cy").forEach((node) =>
    node.addEventListener("change", () => { chat.imageSent = false; }));
  document.querySelectorAll("[data-camera]").forEach((node) =>
    node.addEventListener("click", () => { chat.imageSent = false; }));

  // ------------------------------------------------------------------ server status

  async function pollReady() {
    try {
      const response = await fetch("health/ready", { headers: authHeaders(), cache: "no-store" });
      el.serverStatus.textContent = response.ok ? "model ready" : "loading…";
      el.serverStatus.className = "pill " + (response.ok ? "pill-ok" : "pill-warn");
    } catch (err) {
      el.serverStatus.textContent = "offline";
      el.serverStatus.className = "pill pill-warn";
    }
  }

  selectCamera("default");
  drawBev();
  pollReady();
  setInterval(pollReady, 10000);
})();
