// The WebSocket to the shim: JSON text messages both ways, the camera as binary JPEG messages.
// Reconnects by itself (0.25 s, doubling to 2 s). Sending is latest-value: while the socket's buffer is backed up
// a frame is dropped rather than queued (an old hand pose is worth nothing).

const MAX_BUFFERED = 32 * 1024; // bytes

export class Link {
  constructor(url, { onMessage = () => {}, onCamera = () => {}, onState = () => {} } = {}) {
    this.url = url;
    this.handlers = { onMessage, onCamera, onState };
    this.ws = null;
    this.stats = { connects: 0, closes: 0, sent: 0, dropped: 0, received: 0, camera: 0, lastClose: "" };
    this.delay = 250;
    this.closed = false;
    this.connect();
  }

  get open() {
    return this.ws !== null && this.ws.readyState === WebSocket.OPEN;
  }

  connect() {
    if (this.closed) return;
    const ws = new WebSocket(this.url);
    ws.binaryType = "blob";
    this.ws = ws;
    ws.onopen = () => {
      this.delay = 250;
      this.stats.connects++;
      this.send({ v: 1, type: "hello", agent: navigator.userAgent, xr: this.xrKind || "none" });
      this.handlers.onState(true);
    };
    ws.onmessage = (ev) => {
      this.stats.received++;
      if (typeof ev.data !== "string") {
        this.stats.camera++;
        this.handlers.onCamera(ev.data);
        return;
      }
      let msg;
      try {
        msg = JSON.parse(ev.data);
      } catch (e) {
        return;
      }
      if (msg.type === "ping") {
        this.send({ v: 1, type: "pong", id: msg.id, t_ms: performance.timeOrigin + performance.now() }, true);
        return;
      }
      this.handlers.onMessage(msg);
    };
    ws.onclose = (ev) => {
      if (this.ws !== ws) return;
      this.stats.closes++;
      this.stats.lastClose = `${ev.code} ${ev.reason}`;
      this.ws = null;
      this.handlers.onState(false);
      setTimeout(() => this.connect(), this.delay);
      this.delay = Math.min(2000, this.delay * 2);
    };
    ws.onerror = () => {}; // onclose follows
  }

  // Returns whether the message went out. `always`: small control messages bypass the backlog check.
  send(obj, always = false) {
    if (!this.open) return false;
    if (!always && this.ws.bufferedAmount > MAX_BUFFERED) {
      this.stats.dropped++;
      return false;
    }
    this.ws.send(JSON.stringify(obj));
    this.stats.sent++;
    return true;
  }

  close() {
    this.closed = true;
    if (this.ws) this.ws.close();
  }
}
