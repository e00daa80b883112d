// One XR frame -> one "frame" message for the shim (clients/webxr/messages.py). The same code reads a real
// XRFrame on the headset and the scripted stand-in's frame (sim-xr.js) in tests.

import { quatFromMatrix } from "./math3d.js";

export const PROTOCOL_VERSION = 1;
export const JOINTS = [
  "wrist",
  "thumb-metacarpal", "thumb-phalanx-proximal", "thumb-phalanx-distal", "thumb-tip",
  "index-finger-metacarpal", "index-finger-phalanx-proximal", "index-finger-phalanx-intermediate",
  "index-finger-phalanx-distal", "index-finger-tip",
  "middle-finger-metacarpal", "middle-finger-phalanx-proximal", "middle-finger-phalanx-intermediate",
  "middle-finger-phalanx-distal", "middle-finger-tip",
  "ring-finger-metacarpal", "ring-finger-phalanx-proximal", "ring-finger-phalanx-intermediate",
  "ring-finger-phalanx-distal", "ring-finger-tip",
  "pinky-finger-metacarpal", "pinky-finger-phalanx-proximal", "pinky-finger-phalanx-intermediate",
  "pinky-finger-phalanx-distal", "pinky-finger-tip",
];
export const FINGERTIPS = [4, 9, 14, 19, 24]; // thumb..pinky, indices into JOINTS

const round = (v) => Math.round(v * 1e5) / 1e5; // 10 um / 1e-5: well below tracking noise, keeps JSON short
const matrices = new Float32Array(16 * JOINTS.length);

// A hand's 25 joint poses as 175 numbers (x, y, z, qx, qy, qz, qw per joint), or null when not fully tracked.
export function readHand(frame, hand, refSpace) {
  const spaces = JOINTS.map((name) => hand.get(name));
  if (spaces.some((s) => !s)) return null;
  if (typeof frame.fillPoses === "function") {
    if (!frame.fillPoses(spaces, refSpace, matrices)) return null;
  } else {
    for (let i = 0; i < spaces.length; i++) {
      const pose = frame.getJointPose(spaces[i], refSpace);
      if (!pose) return null;
      matrices.set(pose.transform.matrix, 16 * i);
    }
  }
  const out = new Array(7 * JOINTS.length);
  for (let i = 0; i < JOINTS.length; i++) {
    const o = 16 * i;
    const q = quatFromMatrix(matrices, o);
    out.splice(7 * i, 7, round(matrices[o + 12]), round(matrices[o + 13]), round(matrices[o + 14]),
      round(q[0]), round(q[1]), round(q[2]), round(q[3]));
  }
  return out;
}

// xr-standard gamepad mapping: buttons[0] is the trigger, buttons[1] the squeeze (grip).
export function readController(frame, source, refSpace) {
  if (!source.gripSpace || !source.gamepad) return null;
  const pose = frame.getPose(source.gripSpace, refSpace);
  if (!pose) return null;
  const p = pose.transform.position, q = pose.transform.orientation;
  const b = source.gamepad.buttons || [];
  const value = (i) => Math.min(1, Math.max(0, b[i] ? b[i].value : 0));
  return {
    kind: "controller",
    pose: [p.x, p.y, p.z, q.x, q.y, q.z, q.w].map(round),
    trigger: value(0),
    grip: value(1),
  };
}

export function readInput(frame, source, refSpace) {
  if (source.hand) {
    const joints = readHand(frame, source.hand, refSpace);
    return joints ? { kind: "hand", joints } : null;
  }
  return readController(frame, source, refSpace);
}

// The message for this frame. tMs: the frame's time on the page clock, Unix ms.
export function buildFrameMessage(seq, tMs, frame, refSpace) {
  const msg = { v: PROTOCOL_VERSION, type: "frame", seq, t_ms: tMs, right: null, left: null };
  for (const source of frame.session.inputSources) {
    if (source.handedness !== "right" && source.handedness !== "left") continue;
    const input = readInput(frame, source, refSpace);
    // A hand beats a controller on the same side (Quest reports either, not both, per side).
    if (input && (!msg[source.handedness] || input.kind === "hand")) msg[source.handedness] = input;
  }
  return msg;
}
