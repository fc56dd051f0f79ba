// The kit's offline 3D view (geostyle_lab.viz.interactive_view_html): a 2D canvas, no library.
(function () {
  var root = document.getElementById("__VIEW_ID__");
  if (!root || root.dataset.ready) return;
  root.dataset.ready = "1";
  var spec = JSON.parse(root.querySelector("script[type='application/json']").textContent);
  function bytes(s) { var b = atob(s), a = new Uint8Array(b.length); for (var i = 0; i < b.length; i++) a[i] = b.charCodeAt(i); return a; }
  var cam = {az: spec.azimuth, el: spec.elevation, dist: spec.distance};
  var views = [];
  spec.items.forEach(function (it, k) {
    var fig = root.querySelectorAll("figure")[k];
    var img = fig.querySelector("img");
    var canvas = document.createElement("canvas");
    canvas.width = spec.width; canvas.height = spec.height;
    canvas.style.cursor = "grab"; canvas.style.touchAction = "none";
    canvas.className = "gs3d-canvas";
    if (img) fig.replaceChild(canvas, img); else fig.insertBefore(canvas, fig.firstChild);
    var q = new Uint16Array(bytes(it.positions).buffer), n = q.length / 3, P = new Float32Array(q.length);
    for (var i = 0; i < q.length; i++) P[i] = it.lo[i % 3] + q[i] / 65535 * (it.hi[i % 3] - it.lo[i % 3]);
    var F = it.wide ? new Uint32Array(bytes(it.faces).buffer) : new Uint16Array(bytes(it.faces).buffer);
    var C = it.colors ? bytes(it.colors) : null;
    var pal = it.palette;
    var L = it.lines ? new Float32Array(bytes(it.lines).buffer) : null;
    var Q = it.points ? new Float32Array(bytes(it.points).buffer) : null;
    views.push({canvas: canvas, ctx: canvas.getContext("2d"), P: P, n: n, F: F, C: C, pal: pal,
                L: L, lc: it.line_color, Q: Q, base: it.color, order: new Uint32Array(F.length / 3)});
  });
  function draw() {
    views.forEach(function (v) {
      var w = v.canvas.width, h = v.canvas.height, ctx = v.ctx;
      var az = cam.az * Math.PI / 180, el = cam.el * Math.PI / 180;
      var ex = Math.cos(el) * Math.sin(az), ey = Math.sin(el), ez = Math.cos(el) * Math.cos(az);
      var rx = ez, rz = -ex, rn = Math.hypot(rx, rz); rx /= rn; rz /= rn;  // right = up x back
      var ux = -ey * rz, uy = ez * rx - ex * rz, uz = ey * rx;            // up = back x right
      var f = 0.5 * h / Math.tan(spec.fov * Math.PI / 360), d = cam.dist;
      var X = new Float32Array(v.n), Y = new Float32Array(v.n), Z = new Float32Array(v.n);
      function project(px, py, pz, out, j) {
        var cx = px * rx + pz * rz, cy = px * ux + py * uy + pz * uz, cz = d - (px * ex + py * ey + pz * ez);
        out[0][j] = w / 2 + f * cx / cz; out[1][j] = h / 2 - f * cy / cz; out[2][j] = cz;
      }
      var pr = [X, Y, Z];
      for (var i = 0; i < v.n; i++) project(v.P[3 * i], v.P[3 * i + 1], v.P[3 * i + 2], pr, i);
      var m = v.F.length / 3, depth = new Float32Array(m), F = v.F;
      for (var t = 0; t < m; t++) { depth[t] = Z[F[3 * t]] + Z[F[3 * t + 1]] + Z[F[3 * t + 2]]; v.order[t] = t; }
      v.order.sort(function (a, b) { return depth[b] - depth[a]; });
      ctx.fillStyle = "#fff"; ctx.fillRect(0, 0, w, h); ctx.lineJoin = "round"; ctx.lineWidth = 0.6;
      for (var s = 0; s < m; s++) {
        var t = v.order[s], a = F[3 * t], b = F[3 * t + 1], c = F[3 * t + 2];
        var P = v.P;
        var e1x = P[3 * b] - P[3 * a], e1y = P[3 * b + 1] - P[3 * a + 1], e1z = P[3 * b + 2] - P[3 * a + 2];
        var e2x = P[3 * c] - P[3 * a], e2y = P[3 * c + 1] - P[3 * a + 1], e2z = P[3 * c + 2] - P[3 * a + 2];
        var nx = e1y * e2z - e1z * e2y, ny = e1z * e2x - e1x * e2z, nz = e1x * e2y - e1y * e2x;
        var nn = Math.hypot(nx, ny, nz) || 1;
        var k = 0.3 + 0.7 * Math.abs((nx * ex + ny * ey + nz * ez) / nn);
        var col = v.C ? v.pal[v.C[t]] : v.base;
        var style = "rgb(" + Math.round(col[0] * k) + "," + Math.round(col[1] * k) + "," + Math.round(col[2] * k) + ")";
        ctx.fillStyle = style; ctx.strokeStyle = style;
        ctx.beginPath(); ctx.moveTo(X[a], Y[a]); ctx.lineTo(X[b], Y[b]); ctx.lineTo(X[c], Y[c]); ctx.closePath();
        ctx.fill(); ctx.stroke();
      }
      var tmp = [new Float32Array(2), new Float32Array(2), new Float32Array(2)];
      if (v.L) {
        ctx.lineWidth = 1.5; ctx.strokeStyle = v.lc; ctx.beginPath();
        for (var s = 0; s < v.L.length; s += 6) {
          project(v.L[s], v.L[s + 1], v.L[s + 2], tmp, 0); project(v.L[s + 3], v.L[s + 4], v.L[s + 5], tmp, 1);
          ctx.moveTo(tmp[0][0], tmp[1][0]); ctx.lineTo(tmp[0][1], tmp[1][1]);
        }
        ctx.stroke();
      }
      if (v.Q) {
        ctx.fillStyle = "crimson";
        for (var s = 0; s < v.Q.length; s += 3) {
          project(v.Q[s], v.Q[s + 1], v.Q[s + 2], tmp, 0);
          ctx.beginPath(); ctx.arc(tmp[0][0], tmp[1][0], 2.5, 0, 2 * Math.PI); ctx.fill();
        }
      }
    });
  }
  var drag = null;
  views.forEach(function (v) {
    v.canvas.addEventListener("pointerdown", function (e) { drag = [e.clientX, e.clientY]; v.canvas.setPointerCapture(e.pointerId); v.canvas.style.cursor = "grabbing"; });
    v.canvas.addEventListener("pointerup", function () { drag = null; v.canvas.style.cursor = "grab"; });
    v.canvas.addEventListener("pointermove", function (e) {
      if (!drag) return;
      cam.az -= (e.clientX - drag[0]) * 0.5; cam.el = Math.max(-89, Math.min(89, cam.el + (e.clientY - drag[1]) * 0.5));
      drag = [e.clientX, e.clientY]; root.dataset.azimuth = cam.az.toFixed(1); draw();
    });
    v.canvas.addEventListener("wheel", function (e) {
      e.preventDefault(); cam.dist = Math.max(1, Math.min(20, cam.dist * (e.deltaY > 0 ? 1.1 : 1 / 1.1))); draw();
    }, {passive: false});
  });
  draw();
})();
