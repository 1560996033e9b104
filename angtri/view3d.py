"""The report's interactive 3-D view: the cloud and the cameras as frusta.

`cloud_view(xyz, rgb, error, scene)` returns an HTML fragment (a canvas,
the data and a small script) that report.html embeds: no network, no
library, a 2-D canvas (no WebGL, so it also draws in a headless browser).
Drag to orbit, shift-drag (or the right button) to pan, the wheel to zoom;
a button switches the points' colour between their RGB and their mean
reprojection error (blue: low, red: high, clipped at the 2nd and 98th
percentiles).

The points travel as base64 bytes: coordinates as int16 over the cloud's
box (its 0.5-99.5 percentile box, widened by half: points beyond it are
left out of the view), colours as three uint8, errors as one uint8: 10
bytes a point before base64, 1.3 MB at 100,000 points; beyond
`MAX_POINTS`, a fixed random subsample (said under the view).
"""
import base64
import json

import numpy as np

MAX_POINTS = 150_000


def _b64(a):
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def _frustum(cam):
    """(half width, half height) of a camera's image at unit depth, for its
    frustum: from its focal length where it has one, a 90 degree view for
    the others (360 cameras), at most 1.5."""
    if cam.model_name in ("EQUIRECTANGULAR",):
        return 1.0, 0.5
    f = float(cam.params[0])
    return min(cam.width / 2 / f, 1.5), min(cam.height / 2 / f, 1.5)


def cloud_view(xyz, rgb, error, scene, *, seed=0):
    """HTML fragment of the 3-D view of points xyz (N, 3) world, rgb (N, 3)
    uint8, error (N,) px, with the cameras of `scene` (its images' poses)."""
    xyz = np.asarray(xyz, np.float64).reshape(-1, 3)
    ok = np.isfinite(xyz).all(1)
    note = []
    idx = np.flatnonzero(ok)
    C = np.asarray(scene.centres, np.float64)
    R = np.asarray(scene.rotations, np.float64)
    ref = xyz[idx] if len(idx) else (C if len(C) else np.zeros((1, 3)))
    lo, hi = np.percentile(ref, 0.5, axis=0), np.percentile(ref, 99.5, axis=0)
    mid, half = (lo + hi) / 2, np.maximum((hi - lo) / 2 * 1.5, 1e-9)
    lo, hi = mid - half, mid + half
    inside = idx[((xyz[idx] >= lo) & (xyz[idx] <= hi)).all(1)]
    if len(inside) < len(idx):
        note.append(f"{len(idx) - len(inside)} far points left out")
    if len(inside) > MAX_POINTS:
        inside = np.sort(np.random.default_rng(seed).choice(inside, MAX_POINTS, replace=False))
        note.append(f"{MAX_POINTS} of {len(idx)} points shown")
    scale = (hi - lo) / 65535.0
    q = np.round((xyz[inside] - lo) / scale - 32768).clip(-32768, 32767).astype("<i2")
    e = np.asarray(error, np.float64).reshape(-1)[inside]
    fin = np.isfinite(e)
    elo, ehi = (np.percentile(e[fin], [2, 98]) if fin.any() else (0.0, 1.0))
    ehi = max(ehi, elo + 1e-9)
    eq = np.where(fin, np.round((e - elo) / (ehi - elo) * 255), 0).clip(0, 255).astype(np.uint8)
    # the initial view: from behind the cameras, along their mean viewing direction, their up
    fwd = R[:, 2, :].mean(0) if len(R) else np.array([0.0, 0.0, 1.0])
    up = -R[:, 1, :].mean(0) if len(R) else np.array([0.0, -1.0, 0.0])
    if np.linalg.norm(fwd) < 1e-6:   # cameras all round (a 360 ring): look down their mean up
        fwd = -up if np.linalg.norm(up) > 1e-6 else np.array([0.0, 0.0, 1.0])
        up = np.cross(fwd, [1.0, 0.0, 0.0]) if abs(fwd[0]) < 0.9 else np.cross(fwd, [0.0, 1.0, 0.0])
    fwd = fwd / np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    if np.linalg.norm(right) < 1e-6:
        right = np.cross(fwd, [0.0, 0.0, 1.0] if abs(fwd[2]) < 0.9 else [1.0, 0.0, 0.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, fwd)
    cams = []
    for k in range(scene.num_images):
        hx, hy = _frustum(scene.camera(k))
        cams.append([*np.round(C[k], 6).tolist(), *np.round(R[k].ravel(), 6).tolist(), round(hx, 4), round(hy, 4)])
    centre = np.median(xyz[inside], 0) if len(inside) else ref.mean(0)
    extent = float(np.linalg.norm(hi - lo) / 1.5)
    size = 0.04 * extent   # the frusta's depth: a 25th of the scene, less where cameras stand closer
    if len(C) > 1:
        from scipy.spatial import cKDTree
        spacing = float(np.median(cKDTree(C).query(C, 2)[0][:, 1]))
        size = min(size, max(0.6 * spacing, 0.005 * extent))
    data = {"n": int(len(inside)), "lo": lo.tolist(), "scale": scale.tolist(), "xyz": _b64(q),
            "rgb": _b64(np.asarray(rgb, np.uint8).reshape(-1, 3)[inside]), "err": _b64(eq),
            "err_range": [float(elo), float(ehi)], "cams": cams, "centre": centre.tolist(),
            "basis": [right.tolist(), up.tolist(), fwd.tolist()],
            "extent": extent, "frustum": size}
    payload = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    caption = (f"{len(inside)} points, {scene.num_images} cameras. Drag: orbit; shift-drag or right "
               f"button: pan; wheel: zoom." + (" " + "; ".join(note) + "." if note else ""))
    return (f'<div id="view3d" data-state="loading"><canvas width="1000" height="600" '
            f'style="border:1px solid #ddd;background:#fff;max-width:100%;cursor:grab"></canvas>'
            f'<div><button type="button" data-colour="rgb">colour: RGB</button> '
            f'<button type="button" data-colour="error">colour: error '
            f'({elo:.2g}-{ehi:.2g} px)</button> <small>{caption}</small></div>'
            f'<script type="application/json" id="view3d-data">{payload}</script>'
            f'<script>{_JS}</script></div>')


_JS = r"""
(function () {
  var el = document.getElementById('view3d');
  try {
    var D = JSON.parse(document.getElementById('view3d-data').textContent);
    var bytes = function (s) { var b = atob(s), a = new Uint8Array(b.length); for (var i = 0; i < b.length; i++) a[i] = b.charCodeAt(i); return a; };
    var n = D.n, q = new Int16Array(bytes(D.xyz).buffer), rgb = bytes(D.rgb), err = bytes(D.err);
    var P = new Float32Array(3 * n);
    for (var i = 0; i < n; i++) for (var j = 0; j < 3; j++) P[3 * i + j] = D.lo[j] + (q[3 * i + j] + 32768) * D.scale[j];
    var cv = el.querySelector('canvas'), ctx = cv.getContext('2d'), W = cv.width, H = cv.height;
    var img = ctx.createImageData(W, H), zb = new Float32Array(W * H);
    var yaw = 0, pitch = 0, dist = 0.8 * D.extent, target = D.centre.slice(), mode = 'rgb', F = 0.9 * Math.min(W, H);
    var B = D.basis;
    function view() {   // world -> view rows: orbit (yaw about up, pitch about right) of the basis
      var cy = Math.cos(yaw), sy = Math.sin(yaw), cp = Math.cos(pitch), sp = Math.sin(pitch);
      var r = [], u = [], f = [];
      for (var j = 0; j < 3; j++) { r[j] = cy * B[0][j] - sy * B[2][j]; f[j] = sy * B[0][j] + cy * B[2][j]; }
      for (j = 0; j < 3; j++) { u[j] = cp * B[1][j] - sp * f[j]; }
      var f2 = []; for (j = 0; j < 3; j++) f2[j] = sp * B[1][j] + cp * f[j];
      return [r, u, f2];
    }
    function colour(i, out) {
      if (mode === 'rgb') { out[0] = rgb[3 * i]; out[1] = rgb[3 * i + 1]; out[2] = rgb[3 * i + 2]; return; }
      var s = err[i] / 255; out[0] = 40 + 215 * s; out[1] = 90 + 120 * (1 - Math.abs(2 * s - 1)); out[2] = 230 - 200 * s;
    }
    function draw() {
      var V = view(), d = img.data, c = [0, 0, 0];
      d.fill(255); zb.fill(Infinity);
      var near = 1e-3 * D.extent;
      for (var i = 0; i < n; i++) {
        var x = P[3 * i] - target[0], y = P[3 * i + 1] - target[1], z = P[3 * i + 2] - target[2];
        var vz = V[2][0] * x + V[2][1] * y + V[2][2] * z + dist;
        if (vz < near) continue;
        var sx = Math.round(W / 2 + F * (V[0][0] * x + V[0][1] * y + V[0][2] * z) / vz);
        var sy = Math.round(H / 2 - F * (V[1][0] * x + V[1][1] * y + V[1][2] * z) / vz);
        if (sx < 0 || sy < 0 || sx >= W - 1 || sy >= H - 1) continue;
        colour(i, c);
        for (var k = 0; k < 4; k++) {
          var p = (sy + (k >> 1)) * W + sx + (k & 1);
          if (vz < zb[p]) { zb[p] = vz; d[4 * p] = c[0]; d[4 * p + 1] = c[1]; d[4 * p + 2] = c[2]; d[4 * p + 3] = 255; }
        }
      }
      ctx.putImageData(img, 0, 0);
      var s = D.frustum;
      ctx.strokeStyle = '#d62728'; ctx.lineWidth = 1;
      function pr(p) {
        var x = p[0] - target[0], y = p[1] - target[1], z = p[2] - target[2];
        var vz = V[2][0] * x + V[2][1] * y + V[2][2] * z + dist;
        if (vz < near) return null;
        return [W / 2 + F * (V[0][0] * x + V[0][1] * y + V[0][2] * z) / vz, H / 2 - F * (V[1][0] * x + V[1][1] * y + V[1][2] * z) / vz];
      }
      for (var m = 0; m < D.cams.length; m++) {
        var a = D.cams[m], C = [a[0], a[1], a[2]], hx = a[12], hy = a[13], pts = [];
        var corners = [[-hx, -hy], [hx, -hy], [hx, hy], [-hx, hy]];
        for (var k2 = 0; k2 < 4; k2++) {   // corner (x, y, 1) in the camera, R^T to the world
          var cx = corners[k2][0], cyy = corners[k2][1], w = [];
          for (var j = 0; j < 3; j++) w[j] = C[j] + s * (a[3 + j] * cx + a[6 + j] * cyy + a[9 + j]);
          pts.push(pr(w));
        }
        var o = pr(C);
        if (!o || pts.some(function (p) { return !p; })) continue;
        ctx.beginPath();
        for (k2 = 0; k2 < 4; k2++) { ctx.moveTo(o[0], o[1]); ctx.lineTo(pts[k2][0], pts[k2][1]); }
        ctx.moveTo(pts[3][0], pts[3][1]);
        for (k2 = 0; k2 < 4; k2++) ctx.lineTo(pts[k2][0], pts[k2][1]);
        ctx.stroke();
      }
      el.setAttribute('data-state', 'drawn ' + n + ' points ' + D.cams.length + ' cameras');
    }
    var drag = null;
    cv.addEventListener('contextmenu', function (e) { e.preventDefault(); });
    cv.addEventListener('mousedown', function (e) { drag = {x: e.clientX, y: e.clientY, pan: e.shiftKey || e.button === 2}; });
    window.addEventListener('mouseup', function () { drag = null; });
    window.addEventListener('mousemove', function (e) {
      if (!drag) return;
      var dx = e.clientX - drag.x, dy = e.clientY - drag.y;
      drag.x = e.clientX; drag.y = e.clientY;
      if (drag.pan) {
        var V = view(), k = dist / F;
        for (var j = 0; j < 3; j++) target[j] += k * (-dx * V[0][j] + dy * V[1][j]);
      } else {
        yaw += dx * 0.01; pitch = Math.max(-1.5, Math.min(1.5, pitch + dy * 0.01));
      }
      draw();
    });
    cv.addEventListener('wheel', function (e) { e.preventDefault(); dist *= Math.pow(1.1, e.deltaY > 0 ? 1 : -1); draw(); }, {passive: false});
    el.querySelectorAll('button').forEach(function (b) {
      b.addEventListener('click', function () { mode = b.getAttribute('data-colour'); draw(); });
    });
    draw();
  } catch (e) {
    el.setAttribute('data-state', 'error: ' + e);
    throw e;
  }
})();
"""
