// The FDF video through a Janus SFU (README, "Many viewers: Janus"): the robot publishes one
// RTP stream to a Janus streaming mountpoint, and this page watches it with Janus's REST API
// over plain fetch() (no janus.js to ship): create a session, attach the streaming plugin,
// "watch" the mountpoint, answer Janus's offer, "start". A long poll on the session brings
// Janus's events and keeps the session alive. Frames are counted as stream.js counts them,
// and the latency probe works when this page is served by the robot (its /api/clock).

import { countFrames, waitForIce } from "./stream.js";
import { LatencyProbe } from "./latency.js";

const ICE_GATHER_TIMEOUT_MS = 3000;
const RETRY_MS = 2000;

const transaction = () => Math.random().toString(36).slice(2, 14);

export class JanusViewer {
  /**
   * @param {HTMLVideoElement} video
   * @param {{server: string, mountpoint: number, onState?: (s: string) => void}} options
   *   server: Janus's REST endpoint, e.g. http://sfu.example.org:8088/janus
   */
  constructor(video, options) {
    this.video = video;
    this.server = options.server.replace(/\/$/, "");
    this.mountpoint = options.mountpoint;
    this.onState = options.onState || (() => {});
    this.state = "idle";
    this.frames = 0;
    this.frameTimes = []; // wall-clock ms of the presented frames (for tests)
    this.pc = null;
    this.session = null;
    this._events = new Map(); // handle -> resolve of the next event with a JSEP
  }

  _setState(state) {
    this.state = state;
    this.onState(state);
  }

  async _post(path, body) {
    const res = await fetch(this.server + path, {
      method: "POST",
      headers: { "Content-Type": "application/json" },
      body: JSON.stringify({ ...body, transaction: transaction() }),
    });
    const msg = await res.json();
    if (msg.janus === "error") throw new Error(`Janus: ${msg.error.reason}`);
    return msg;
  }

  /** Long poll: every event of the session (and its keep-alive) until it ends. */
  async _poll(session) {
    while (this.session === session) {
      try {
        const res = await fetch(`${this.server}/${session}?maxev=1&rid=${Date.now()}`);
        const msg = await res.json();
        if (msg.jsep && this._events.has(msg.sender)) {
          this._events.get(msg.sender)(msg.jsep);
          this._events.delete(msg.sender);
        }
        if (msg.janus === "error" || msg.janus === "hangup") throw new Error(msg.janus);
      } catch (err) {
        if (this.session === session) this._retry(String(err.message || err));
        return;
      }
    }
  }

  async start() {
    countFrames(this.video, (now) => {
      this.frames += 1;
      this.frameTimes.push(performance.timeOrigin + now);
      if (this.frameTimes.length > 40000) this.frameTimes.splice(0, 10000);
    });
    await this._connect();
  }

  async _connect() {
    this._setState("connecting");
    try {
      const session = (await this._post("", { janus: "create" })).data.id;
      this.session = session;
      const attached = await this._post(`/${session}`, {
        janus: "attach",
        plugin: "janus.plugin.streaming",
      });
      const handle = attached.data.id;
      const offer = new Promise((resolve) => this._events.set(handle, resolve));
      this._poll(session);
      await this._post(`/${session}/${handle}`, {
        janus: "message",
        body: { request: "watch", id: this.mountpoint },
      });
      const pc = new RTCPeerConnection({});
      this.pc = pc;
      pc.ontrack = (ev) => {
        // As stream.js does: show each frame as soon as it is decoded.
        if ("jitterBufferTarget" in ev.receiver) ev.receiver.jitterBufferTarget = 0;
        this.video.srcObject = ev.streams[0] || new MediaStream([ev.track]);
        this.video.play().catch(() => {});
      };
      pc.onconnectionstatechange = () => {
        if (pc !== this.pc) return;
        if (pc.connectionState === "connected") this._setState("connected");
        if (pc.connectionState === "failed") this._retry("connection failed");
      };
      await pc.setRemoteDescription(await offer);
      await pc.setLocalDescription(await pc.createAnswer());
      await waitForIce(pc, ICE_GATHER_TIMEOUT_MS);
      const { type, sdp } = pc.localDescription;
      await this._post(`/${session}/${handle}`, {
        janus: "message",
        body: { request: "start" },
        jsep: { type, sdp, trickle: false },
      });
      // Zero playout delay where the mountpoint allows it (playoutdelay_ext = true), as the
      // robot asks of its own viewers: no jitter buffer, so less latency.
      const mids = pc.getTransceivers().map((t) => t.mid).filter((mid) => mid !== null);
      await this._post(`/${session}/${handle}`, {
        janus: "message",
        body: {
          request: "configure",
          streams: mids.map((mid) => ({ mid, min_delay: 0, max_delay: 0 })),
        },
      });
    } catch (err) {
      this._retry(String(err.message || err));
    }
  }

  _retry(reason) {
    this.session = null;
    if (this.pc) this.pc.close();
    this.pc = null;
    this._setState(`reconnecting: ${reason}`);
    clearTimeout(this._retryTimer);
    this._retryTimer = setTimeout(() => this._connect(), RETRY_MS);
  }
}

/** The page: ?janus=URL of Janus's REST API (default: port 8088 of this host), &id=N the
 * mountpoint (default 1), &probe=1 to force the latency probe. */
export function boot() {
  const params = new URLSearchParams(window.location.search);
  const video = document.getElementById("video");
  const shown = document.getElementById("state");
  const server = params.get("janus") || `${location.protocol}//${location.hostname}:8088/janus`;
  const stream = new JanusViewer(video, {
    server,
    mountpoint: Number(params.get("id") || 1),
    onState: (s) => { shown.textContent = s; },
  });
  const probe = new LatencyProbe(video, { force: params.get("probe") === "1" });
  window.telestitch = { stream, probe, video };
  stream.start();
  probe.start();
  return window.telestitch;
}
