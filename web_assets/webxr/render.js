// What the operator sees in the headset: the robot's camera on a panel, a status panel (engaged, control source,
// latency, the engage gesture's progress), and fingertip force cues (a cube on each tracked fingertip, growing
// and turning from white to red with the robot's fingertip force; beside the controller when controllers are
// used). Plain WebGL2, no library.

import { fromPose, multiply } from "./math3d.js";

const VS = `#version 300 es
uniform mat4 u_mvp;
in vec3 a_pos;
in vec2 a_uv;
out vec2 v_uv;
void main() { v_uv = a_uv; gl_Position = u_mvp * vec4(a_pos, 1.0); }`;
const FS = `#version 300 es
precision mediump float;
uniform sampler2D u_tex;
uniform vec4 u_color;
uniform float u_textured;
in vec2 v_uv;
out vec4 o_color;
void main() { o_color = u_textured > 0.5 ? texture(u_tex, v_uv) : u_color; }`;

// Panels in the reference space (metres; the operator starts at the origin facing -Z, local-floor: y up from
// the floor).
export const CAMERA_PANEL = { center: [0, 1.45, -1.1], size: [0.8, 0.6] };
export const STATUS_PANEL = { center: [0, 1.0, -1.1], size: [0.8, 0.25] };
export const FORCE_FULL_N = 10; // the cue is full size and red at this force

function compile(gl, type, src) {
  const s = gl.createShader(type);
  gl.shaderSource(s, src);
  gl.compileShader(s);
  if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
  return s;
}

export function forceColor(forceN) {
  const u = Math.min(1, Math.max(0, forceN / FORCE_FULL_N));
  return [1, 1 - 0.85 * u, 1 - 0.85 * u, 0.9];
}

export class Renderer {
  constructor(gl) {
    this.gl = gl;
    const p = gl.createProgram();
    gl.attachShader(p, compile(gl, gl.VERTEX_SHADER, VS));
    gl.attachShader(p, compile(gl, gl.FRAGMENT_SHADER, FS));
    gl.linkProgram(p);
    if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(p));
    this.program = p;
    this.loc = {
      mvp: gl.getUniformLocation(p, "u_mvp"), color: gl.getUniformLocation(p, "u_color"),
      textured: gl.getUniformLocation(p, "u_textured"), tex: gl.getUniformLocation(p, "u_tex"),
      pos: gl.getAttribLocation(p, "a_pos"), uv: gl.getAttribLocation(p, "a_uv"),
    };
    this.quad = this._mesh([-0.5, -0.5, 0, 0, 1, 0.5, -0.5, 0, 1, 1, 0.5, 0.5, 0, 1, 0,
                            -0.5, -0.5, 0, 0, 1, 0.5, 0.5, 0, 1, 0, -0.5, 0.5, 0, 0, 0]);
    this.cube = this._mesh(cubeVertices());
    this.cameraTex = this._texture();
    this.statusTex = this._texture();
    this.hasCamera = false;
    this.statusCanvas = document.createElement("canvas");
    this.statusCanvas.width = 512;
    this.statusCanvas.height = 160;
    this.stats = { cameraUploads: 0, statusUploads: 0, frames: 0 };
  }

  _mesh(data) {
    const gl = this.gl;
    const vao = gl.createVertexArray();
    gl.bindVertexArray(vao);
    const buf = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, buf);
    gl.bufferData(gl.ARRAY_BUFFER, new Float32Array(data), gl.STATIC_DRAW);
    gl.enableVertexAttribArray(this.loc.pos);
    gl.vertexAttribPointer(this.loc.pos, 3, gl.FLOAT, false, 20, 0);
    gl.enableVertexAttribArray(this.loc.uv);
    gl.vertexAttribPointer(this.loc.uv, 2, gl.FLOAT, false, 20, 12);
    gl.bindVertexArray(null);
    return { vao, count: data.length / 5 };
  }

  _texture() {
    const gl = this.gl;
    const t = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, t);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA, 1, 1, 0, gl.RGBA, gl.UNSIGNED_BYTE, new Uint8Array([20, 20, 20, 255]));
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
    gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
    return t;
  }

  // An ImageBitmap (or image / canvas) of the newest camera frame.
  setCamera(image) {
    const gl = this.gl;
    gl.bindTexture(gl.TEXTURE_2D, this.cameraTex);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA, gl.RGBA, gl.UNSIGNED_BYTE, image);
    this.hasCamera = true;
    this.stats.cameraUploads++;
  }

  // s: {engaged, mode, control, rttMs, hapticMs, pinch, connected}
  setStatus(s) {
    const c = this.statusCanvas.getContext("2d");
    c.fillStyle = "#111";
    c.fillRect(0, 0, 512, 160);
    c.fillStyle = !s.connected ? "#888" : s.engaged ? "#2c4" : "#e43";
    c.font = "bold 44px sans-serif";
    c.fillText(!s.connected ? "NO LINK" : s.engaged ? "ENGAGED" : "DISENGAGED", 16, 52);
    c.fillStyle = "#ddd";
    c.font = "24px sans-serif";
    c.fillText(`input: ${s.mode}   control: ${s.control}`, 16, 92);
    const ms = (v) => (v === null || v === undefined ? "-" : `${v.toFixed(0)} ms`);
    c.fillText(`link rtt ${ms(s.rttMs)}   robot->haptics ${ms(s.hapticMs)}`, 16, 124);
    if (s.pinch > 0) {
      c.fillStyle = "#4af";
      c.fillRect(16, 140, 480 * s.pinch, 12);
    }
    const gl = this.gl;
    gl.bindTexture(gl.TEXTURE_2D, this.statusTex);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA, gl.RGBA, gl.UNSIGNED_BYTE, this.statusCanvas);
    this.stats.statusUploads++;
  }

  // views: [{viewport: {x, y, width, height}, projection: Float32Array(16), view: Float32Array(16)}];
  // cues: [{position: [x, y, z], forceN}] fingertip cues in the reference space.
  draw(framebuffer, views, cues) {
    const gl = this.gl;
    gl.bindFramebuffer(gl.FRAMEBUFFER, framebuffer);
    gl.clearColor(0.06, 0.07, 0.09, 1);
    gl.enable(gl.DEPTH_TEST);
    gl.enable(gl.BLEND);
    gl.blendFunc(gl.SRC_ALPHA, gl.ONE_MINUS_SRC_ALPHA);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    gl.useProgram(this.program);
    gl.uniform1i(this.loc.tex, 0);
    gl.activeTexture(gl.TEXTURE0);
    for (const v of views) {
      const vp = v.viewport;
      gl.viewport(vp.x, vp.y, vp.width, vp.height);
      const pv = multiply(v.projection, v.view);
      const panel = (p, tex) => {
        gl.bindTexture(gl.TEXTURE_2D, tex);
        gl.uniform1f(this.loc.textured, 1);
        this._draw(this.quad, multiply(pv, fromPose(p.center, [0, 0, 0, 1], [p.size[0], p.size[1], 1])));
      };
      panel(CAMERA_PANEL, this.cameraTex);
      panel(STATUS_PANEL, this.statusTex);
      gl.uniform1f(this.loc.textured, 0);
      for (const cue of cues) {
        const u = Math.min(1, Math.max(0, cue.forceN / FORCE_FULL_N));
        const size = 0.008 + 0.012 * u;
        gl.uniform4fv(this.loc.color, forceColor(cue.forceN));
        this._draw(this.cube, multiply(pv, fromPose(cue.position, [0, 0, 0, 1], [size, size, size])));
      }
    }
    this.stats.frames++;
  }

  _draw(mesh, mvp) {
    const gl = this.gl;
    gl.uniformMatrix4fv(this.loc.mvp, false, mvp);
    gl.bindVertexArray(mesh.vao);
    gl.drawArrays(gl.TRIANGLES, 0, mesh.count);
  }
}

function cubeVertices() {
  const v = [];
  const faces = [[0, 1, 2], [0, 2, 1], [1, 2, 0]]; // (in-face axes a, b; normal axis c)
  for (const [a, b, c] of faces) {
    for (const sgn of [-0.5, 0.5]) {
      const corner = (s, t) => { const p = [0, 0, 0]; p[a] = s; p[b] = t; p[c] = sgn; return [...p, 0, 0]; };
      v.push(...corner(-0.5, -0.5), ...corner(0.5, -0.5), ...corner(0.5, 0.5));
      v.push(...corner(-0.5, -0.5), ...corner(0.5, 0.5), ...corner(-0.5, 0.5));
    }
  }
  return v; // 6 faces x 2 triangles
}
