// Small 4x4 / quaternion helpers. Matrices are column-major Float32Array(16) (WebGL and WebXR layout);
// quaternions are [x, y, z, w] (WebXR order).

export function identity() {
  const m = new Float32Array(16);
  m[0] = m[5] = m[10] = m[15] = 1;
  return m;
}

export function multiply(a, b) {
  const out = new Float32Array(16);
  for (let c = 0; c < 4; c++) {
    for (let r = 0; r < 4; r++) {
      let s = 0;
      for (let k = 0; k < 4; k++) s += a[k * 4 + r] * b[c * 4 + k];
      out[c * 4 + r] = s;
    }
  }
  return out;
}

// The rigid transform of a pose: position [x, y, z] then rotation q = [x, y, z, w], with a uniform or per-axis scale.
export function fromPose(p, q, scale = [1, 1, 1], out = new Float32Array(16), offset = 0) {
  const [x, y, z, w] = q;
  const [sx, sy, sz] = scale;
  out[offset + 0] = (1 - 2 * (y * y + z * z)) * sx;
  out[offset + 1] = 2 * (x * y + z * w) * sx;
  out[offset + 2] = 2 * (x * z - y * w) * sx;
  out[offset + 3] = 0;
  out[offset + 4] = 2 * (x * y - z * w) * sy;
  out[offset + 5] = (1 - 2 * (x * x + z * z)) * sy;
  out[offset + 6] = 2 * (y * z + x * w) * sy;
  out[offset + 7] = 0;
  out[offset + 8] = 2 * (x * z + y * w) * sz;
  out[offset + 9] = 2 * (y * z - x * w) * sz;
  out[offset + 10] = (1 - 2 * (x * x + y * y)) * sz;
  out[offset + 11] = 0;
  out[offset + 12] = p[0];
  out[offset + 13] = p[1];
  out[offset + 14] = p[2];
  out[offset + 15] = 1;
  return out;
}

// The rotation of a rigid 4x4 (column-major, at `offset`) as a unit quaternion [x, y, z, w].
export function quatFromMatrix(m, offset = 0) {
  const m00 = m[offset], m10 = m[offset + 1], m20 = m[offset + 2];
  const m01 = m[offset + 4], m11 = m[offset + 5], m21 = m[offset + 6];
  const m02 = m[offset + 8], m12 = m[offset + 9], m22 = m[offset + 10];
  const t = m00 + m11 + m22;
  let x, y, z, w;
  if (t > 0) {
    const s = 2 * Math.sqrt(t + 1);
    w = 0.25 * s; x = (m21 - m12) / s; y = (m02 - m20) / s; z = (m10 - m01) / s;
  } else if (m00 > m11 && m00 > m22) {
    const s = 2 * Math.sqrt(1 + m00 - m11 - m22);
    w = (m21 - m12) / s; x = 0.25 * s; y = (m01 + m10) / s; z = (m02 + m20) / s;
  } else if (m11 > m22) {
    const s = 2 * Math.sqrt(1 + m11 - m00 - m22);
    w = (m02 - m20) / s; x = (m01 + m10) / s; y = 0.25 * s; z = (m12 + m21) / s;
  } else {
    const s = 2 * Math.sqrt(1 + m22 - m00 - m11);
    w = (m10 - m01) / s; x = (m02 + m20) / s; y = (m12 + m21) / s; z = 0.25 * s;
  }
  const n = Math.hypot(x, y, z, w);
  return [x / n, y / n, z / n, w / n];
}

// Inverse of a rigid transform (rotation + translation).
export function invertRigid(m) {
  const out = new Float32Array(16);
  for (let r = 0; r < 3; r++) for (let c = 0; c < 3; c++) out[c * 4 + r] = m[r * 4 + c];
  for (let r = 0; r < 3; r++) {
    out[12 + r] = -(out[r] * m[12] + out[4 + r] * m[13] + out[8 + r] * m[14]);
  }
  out[15] = 1;
  return out;
}

export function perspective(fovYRad, aspect, near, far) {
  const f = 1 / Math.tan(fovYRad / 2);
  const m = new Float32Array(16);
  m[0] = f / aspect; m[5] = f; m[10] = (far + near) / (near - far); m[11] = -1;
  m[14] = (2 * far * near) / (near - far);
  return m;
}

export function lerp(a, b, u) {
  return a + (b - a) * u;
}

// Normalized linear interpolation of quaternions along the short arc (exact enough between close key frames).
export function nlerpQuat(a, b, u) {
  const d = a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3];
  const s = d < 0 ? -1 : 1;
  const q = [0, 1, 2, 3].map((i) => lerp(a[i], s * b[i], u));
  const n = Math.hypot(...q);
  return q.map((v) => v / n);
}
