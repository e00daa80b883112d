// The headset page: an immersive WebXR session with hand tracking (controllers as a fallback) streaming one
// frame message per XR frame to the shim over a WebSocket, and showing what comes back (camera, status, forces).
// ?sim=1 replaces navigator.xr with the scripted stand-in (sim-xr.js) and starts at once; window.webxrApp and
// window.webxrSim are the hooks tests use.

import { buildFrameMessage, FINGERTIPS } from "./frame.js";
import { Link } from "./link.js";
import { Renderer } from "./render.js";
import { SimXRSystem, SimXRWebGLLayer } from "./sim-xr.js";

const params = new URLSearchParams(location.search);
const sim = params.has("sim");
const token = params.get("token") || "";
const wsScheme = location.protocol === "https:" ? "wss" : "ws";
const wsUrl = params.get("ws") || `${wsScheme}://${location.host}/ws?token=${encodeURIComponent(token)}`;
const PULSE_MS = 40; // controller vibration pulse per haptics message (the server sends them at 30 Hz)

const $ = (id) => document.getElementById(id);
const state = {
  connected: false, engaged: false, mode: "none", control: "-", reason: "", rttMs: null, hapticMs: null,
  pinch: 0, forces: [0, 0, 0, 0, 0], duty: [0, 0, 0, 0, 0], lastFrame: null,
};
const stats = { xrFrames: 0, framesSent: 0, cameraFrames: 0, haptics: 0, pulses: 0, statusMessages: 0,
                errors: [] };

let renderer = null;
let gl = null;
let session = null;
let refSpace = null;
let seq = 0;
let statusDirty = true;

const link = new Link(wsUrl, {
  onState: (up) => {
    state.connected = up;
    statusDirty = true;
    showStatus();
  },
  onMessage: (msg) => {
    if (msg.type === "status") {
      stats.statusMessages++;
      state.engaged = !!msg.engaged;
      state.mode = msg.mode;
      state.control = msg.control;
      state.reason = msg.reason;
      state.rttMs = msg.rtt_ms;
      state.hapticMs = msg.haptic_latency_ms;
      state.pinch = msg.pinch || 0;
      statusDirty = true;
      showStatus();
    } else if (msg.type === "haptics") {
      stats.haptics++;
      state.forces = msg.forces;
      state.duty = msg.duty;
      vibrate(msg.duty);
      showForces();
    }
  },
  onCamera: async (blob) => {
    stats.cameraFrames++;
    const img = $("camera");
    const old = img.src;
    img.src = URL.createObjectURL(blob);
    if (old.startsWith("blob:")) URL.revokeObjectURL(old);
    if (renderer) {
      try {
        renderer.setCamera(await createImageBitmap(blob));
      } catch (e) {
        stats.errors.push(`camera: ${e}`);
      }
    }
  },
});
link.xrKind = sim ? "sim" : "immersive-vr";

function showStatus() {
  $("s-link").textContent = state.connected ? "connected" : "reconnecting...";
  $("s-engaged").textContent = state.engaged ? "ENGAGED" : "disengaged";
  $("s-engaged").style.color = state.engaged ? "#2c4" : "#e43";
  $("s-mode").textContent = state.mode;
  $("s-control").textContent = `${state.control} ${state.reason ? "(" + state.reason + ")" : ""}`;
  const ms = (v) => (v === null || v === undefined ? "-" : `${v.toFixed(0)} ms`);
  $("s-latency").textContent = `link rtt ${ms(state.rttMs)}, robot state -> haptics ${ms(state.hapticMs)}`;
}

function showForces() {
  $("s-forces").innerHTML = state.forces
    .map((f) => `<span class="bar" style="height:${Math.min(40, 4 * f).toFixed(0)}px"></span>`).join("");
}

// Controller vibration: one short pulse per haptics message, as strong as the largest brake duty.
function vibrate(duty) {
  if (!session || state.mode !== "controller") return;
  const strength = Math.max(...duty);
  if (strength < 0.02) return;
  for (const source of session.inputSources) {
    const act = source.gamepad && source.gamepad.hapticActuators && source.gamepad.hapticActuators[0];
    if (source.handedness === "right" && act) {
      act.pulse(Math.min(1, strength), PULSE_MS);
      stats.pulses++;
    }
  }
}

// Fingertip cues: on the tracked right fingertips, or in a row above the right controller.
function cues(msg) {
  const right = msg && msg.right;
  if (!right) return [];
  if (right.kind === "hand") {
    return FINGERTIPS.map((j, i) => ({ position: right.joints.slice(7 * j, 7 * j + 3), forceN: state.forces[i] }));
  }
  const [x, y, z] = right.pose;
  return state.forces.map((f, i) => ({ position: [x - 0.04 + 0.02 * i, y + 0.06, z], forceN: f }));
}

function onXRFrame(time, frame) {
  session.requestAnimationFrame(onXRFrame);
  stats.xrFrames++;
  const msg = buildFrameMessage(seq++, performance.timeOrigin + time, frame, refSpace);
  state.lastFrame = msg;
  if (link.send(msg)) stats.framesSent++;
  const pose = frame.getViewerPose(refSpace);
  const layer = session.renderState.baseLayer;
  if (!pose || !layer) return;
  if (statusDirty) {
    renderer.setStatus(state);
    statusDirty = false;
  }
  const views = pose.views.map((v) => ({ viewport: layer.getViewport(v), projection: v.projectionMatrix,
                                         view: v.transform.inverse.matrix }));
  renderer.draw(layer.framebuffer, views, cues(msg));
}

async function start() {
  const xr = sim ? new SimXRSystem() : navigator.xr;
  const Layer = sim ? SimXRWebGLLayer : window.XRWebGLLayer;
  session = await xr.requestSession("immersive-vr", {
    requiredFeatures: ["local-floor"],
    optionalFeatures: ["hand-tracking"],
  });
  if (sim) window.webxrSim = session;
  const canvas = $("view");
  gl = canvas.getContext("webgl2", { xrCompatible: true, antialias: false });
  if (!gl) throw new Error("no WebGL2");
  if (gl.makeXRCompatible && !sim) await gl.makeXRCompatible();
  renderer = new Renderer(gl);
  session.updateRenderState({ baseLayer: new Layer(session, gl) });
  refSpace = await session.requestReferenceSpace("local-floor").catch(() => session.requestReferenceSpace("local"));
  session.addEventListener("end", () => {
    session = null;
    $("enter").disabled = false;
    $("enter").textContent = "Enter VR";
  });
  session.requestAnimationFrame(onXRFrame);
  $("enter").textContent = "In VR";
  $("enter").disabled = true;
}

function fail(e) {
  stats.errors.push(String(e));
  $("enter").textContent = `WebXR failed: ${e}`;
}

window.webxrApp = { state, stats, link, start, get session() { return session; },
                    get renderer() { return renderer; } };
showStatus();

if (sim) {
  start().catch(fail);
} else if (!navigator.xr) {
  $("enter").textContent = window.isSecureContext ? "No WebXR in this browser" : "WebXR needs HTTPS";
} else {
  navigator.xr.isSessionSupported("immersive-vr").then((ok) => {
    $("enter").disabled = !ok;
    $("enter").textContent = ok ? "Enter VR" : "immersive-vr not supported";
  });
  $("enter").addEventListener("click", () => start().catch(fail));
}
