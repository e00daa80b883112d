// A scripted stand-in for navigator.xr (page opened with ?sim=1): the same calls the page makes on a headset
// (requestSession, requestReferenceSpace, requestAnimationFrame, inputSources with XRHand / gamepad, fillPoses,
// getJointPose, getPose, getViewerPose, XRWebGLLayer), fed from key frames instead of sensors. Tests drive it
// with `window.webxrSim.play(keyFrames)`; between key frames joints are interpolated, after the last one the
// pose holds (a still hand keeps streaming, as on a headset).
//
// Key frame: {t: seconds from play(), right: INPUT | null, left: INPUT | null} with INPUT as in the wire
// protocol: {kind: "hand", joints: [175 numbers]} or {kind: "controller", pose: [7], trigger, grip}.

import { JOINTS } from "./frame.js";
import { fromPose, identity, invertRigid, lerp, nlerpQuat, perspective } from "./math3d.js";

class SimSpace {
  constructor(kind, source = null, index = 0) {
    this.kind = kind; // "ref" | "joint" | "grip"
    this.source = source;
    this.index = index;
    if (kind === "joint") this.jointName = JOINTS[index];
  }
}

class SimHand extends Map {
  constructor(source) {
    super(JOINTS.map((name, i) => [name, new SimSpace("joint", source, i)]));
  }
}

class SimInputSource {
  constructor(handedness, kind) {
    this.handedness = handedness;
    this.kind = kind;
    this.targetRayMode = "tracked-pointer";
    this.profiles = [];
    this.data = null; // the current INPUT
    this.pulses = [];
    if (kind === "hand") {
      this.hand = new SimHand(this);
      this.gamepad = null;
      this.gripSpace = null;
    } else {
      this.hand = null;
      this.gripSpace = new SimSpace("grip", this);
      const pulses = this.pulses;
      this.gamepad = {
        mapping: "xr-standard",
        buttons: [{ value: 0, pressed: false }, { value: 0, pressed: false }],
        axes: [0, 0, 0, 0],
        hapticActuators: [{ pulse: (value, ms) => { pulses.push([value, ms]); return Promise.resolve(true); } }],
      };
    }
    this.targetRaySpace = this.gripSpace || (this.hand && this.hand.get("wrist"));
  }

  // [x, y, z, qx, qy, qz, qw] of a space of this source.
  pose(space) {
    const d = this.data;
    if (!d) return null;
    if (space.kind === "joint") return d.joints.slice(7 * space.index, 7 * space.index + 7);
    return d.pose;
  }
}

function interpolate(a, b, u) {
  if (!a || !b || a.kind !== b.kind) return a || null;
  const poses = (x, y) => {
    const out = new Array(x.length);
    for (let i = 0; i < x.length; i += 7) {
      for (let k = 0; k < 3; k++) out[i + k] = lerp(x[i + k], y[i + k], u);
      const q = nlerpQuat(x.slice(i + 3, i + 7), y.slice(i + 3, i + 7), u);
      for (let k = 0; k < 4; k++) out[i + 3 + k] = q[k];
    }
    return out;
  };
  if (a.kind === "hand") return { kind: "hand", joints: poses(a.joints, b.joints) };
  return { kind: "controller", pose: poses(a.pose, b.pose), trigger: lerp(a.trigger, b.trigger, u),
           grip: lerp(a.grip, b.grip, u) };
}

class SimXRFrame {
  constructor(session) {
    this.session = session;
  }

  _matrix(space) {
    if (space.kind === "ref") return identity();
    const p = space.source.pose(space);
    return p ? fromPose(p.slice(0, 3), p.slice(3, 7)) : null;
  }

  _pose(space) {
    const p = space.source ? space.source.pose(space) : [0, 0, 0, 0, 0, 0, 1];
    if (!p) return null;
    const matrix = fromPose(p.slice(0, 3), p.slice(3, 7));
    return {
      transform: { position: { x: p[0], y: p[1], z: p[2], w: 1 },
                   orientation: { x: p[3], y: p[4], z: p[5], w: p[6] }, matrix },
      emulatedPosition: false,
    };
  }

  getPose(space, baseSpace) {
    return this._pose(space);
  }

  getJointPose(space, baseSpace) {
    const pose = this._pose(space);
    if (pose) pose.radius = 0.008;
    return pose;
  }

  fillPoses(spaces, baseSpace, out) {
    for (let i = 0; i < spaces.length; i++) {
      const m = this._matrix(spaces[i]);
      if (!m) return false;
      out.set(m, 16 * i);
    }
    return true;
  }

  getViewerPose(baseSpace) {
    const s = this.session;
    const head = fromPose(s.headPosition, [0, 0, 0, 1]);
    const layer = s.renderState.baseLayer;
    const aspect = layer ? layer.framebufferWidth / layer.framebufferHeight : 4 / 3;
    const view = { eye: "none", projectionMatrix: perspective(1.2, aspect, 0.05, 20),
                   transform: { matrix: head, inverse: { matrix: invertRigid(head) } } };
    return { transform: view.transform, views: [view], emulatedPosition: false };
  }
}

export class SimXRSession extends EventTarget {
  constructor(rateHz = 72) {
    super();
    this.rateHz = rateHz;
    this.renderState = { baseLayer: null };
    this.headPosition = [0, 1.25, 0.9]; // a step back: both panels and the hands in view
    this.sources = {};
    this.inputSources = [];
    this.keyFrames = [];
    this.t0 = performance.now();
    this.callbacks = new Map();
    this.nextId = 1;
    this.frames = 0;
    this.ended = false;
    this.timer = setInterval(() => this._tick(), 1000 / rateHz);
  }

  updateRenderState(state) {
    Object.assign(this.renderState, state);
  }

  requestReferenceSpace(type) {
    return Promise.resolve(new SimSpace("ref"));
  }

  requestAnimationFrame(cb) {
    const id = this.nextId++;
    this.callbacks.set(id, cb);
    return id;
  }

  cancelAnimationFrame(id) {
    this.callbacks.delete(id);
  }

  end() {
    clearInterval(this.timer);
    this.ended = true;
    this.dispatchEvent(new Event("end"));
    return Promise.resolve();
  }

  play(keyFrames) {
    this.keyFrames = keyFrames.slice().sort((a, b) => a.t - b.t);
    this.t0 = performance.now();
  }

  _source(side, input) {
    if (!input) return null;
    const key = `${side}-${input.kind}`;
    if (!this.sources[key]) this.sources[key] = new SimInputSource(side, input.kind);
    const s = this.sources[key];
    s.data = input;
    if (input.kind === "controller") {
      s.gamepad.buttons[0].value = input.trigger;
      s.gamepad.buttons[1].value = input.grip;
    }
    return s;
  }

  _sample(tS) {
    const k = this.keyFrames;
    if (!k.length) return { right: null, left: null };
    if (tS <= k[0].t) return k[0];
    for (let i = 1; i < k.length; i++) {
      if (tS <= k[i].t) {
        const u = (tS - k[i - 1].t) / Math.max(1e-9, k[i].t - k[i - 1].t);
        return { right: interpolate(k[i - 1].right, k[i].right, u), left: interpolate(k[i - 1].left, k[i].left, u) };
      }
    }
    return k[k.length - 1];
  }

  _tick() {
    const now = performance.now();
    const cur = this._sample((now - this.t0) / 1000);
    this.inputSources = ["right", "left"].map((side) => this._source(side, cur[side])).filter((s) => s);
    const cbs = [...this.callbacks.values()];
    this.callbacks.clear();
    const frame = new SimXRFrame(this);
    this.frames++;
    for (const cb of cbs) cb(now, frame);
  }
}

export class SimXRSystem {
  constructor(rateHz = 72) {
    this.rateHz = rateHz;
    this.session = null;
  }

  isSessionSupported(mode) {
    return Promise.resolve(mode === "immersive-vr");
  }

  requestSession(mode, options) {
    this.session = new SimXRSession(this.rateHz);
    return Promise.resolve(this.session);
  }
}

// Renders into the page's canvas (the default framebuffer) with one view.
export class SimXRWebGLLayer {
  constructor(session, gl) {
    this.framebuffer = null;
    this.framebufferWidth = gl.canvas.width;
    this.framebufferHeight = gl.canvas.height;
  }

  getViewport(view) {
    return { x: 0, y: 0, width: this.framebufferWidth, height: this.framebufferHeight };
  }
}
