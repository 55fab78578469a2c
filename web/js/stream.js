// The FDF video over WebRTC: offer/answer with the server, automatic reconnection, and a
// frame counter driven by requestVideoFrameCallback. Shared by every page that shows the video.
// Its requests carry the stored token (apiFetch): a robot may need it even to watch. The
// ``media`` option adds the page's other media to each connection (talk.js: the robot's
// microphone, the driver's voice and camera).

import { apiFetch } from "./control.js";

const ICE_GATHER_TIMEOUT_MS = 3000;
const STALL_MS = 4000; // no new frame for this long: reconnect
const RETRY_MS = [500, 1000, 2000, 4000];

export class VideoStream {
  /**
   * @param {HTMLVideoElement} video
   * @param {{onState?: (state: string, detail?: string) => void, offerUrl?: string,
   *   media?: {prepare: (pc: RTCPeerConnection) => void, offerFields: () => Promise<object>,
   *            answered: (pc: RTCPeerConnection, answer: object) => void}}} options
   *   media: adds its transceivers before each offer, its fields to the offer's body, and
   *   hears the answer.
   */
  constructor(video, options = {}) {
    this.video = video;
    this.onState = options.onState || (() => {});
    this.offerUrl = options.offerUrl || "/api/webrtc/offer";
    // Target of the browser's jitter buffer (ms): 0 shows each frame as soon as it is decoded.
    this.jitterBufferMs = options.jitterBufferMs ?? 0;
    this.media = options.media || null;
    this.pc = null;
    this.state = "idle";
    this.frames = 0; // frames presented (requestVideoFrameCallback)
    this.presentedFrames = 0; // metadata.presentedFrames of the last callback
    this.frameTimes = []; // wall-clock ms of the last presented frames (for benchmarks)
    this.fps = 0;
    this.lastFrameAt = 0;
    this.connectedAt = null;
    this.firstFrameMs = null;
    this.attempt = 0;
    this._fpsWindow = [];
    this._frameListeners = new Set();
    this._stopped = false;
    this._watchdog = null;
  }

  /** Called with (now, metadata) for every presented frame. */
  onFrame(fn) {
    this._frameListeners.add(fn);
    return () => this._frameListeners.delete(fn);
  }

  _setState(state, detail) {
    this.state = state;
    this.onState(state, detail);
  }

  async start() {
    this._stopped = false;
    // Leaving the page closes the connection at once, so the server stops encoding for it.
    window.addEventListener("pagehide", () => this.stop(), { once: true });
    this._countFrames();
    this._watchdog = setInterval(() => this._check(), 1000);
    await this._connect();
  }

  stop() {
    this._stopped = true;
    clearInterval(this._watchdog);
    this._close();
    this._setState("stopped");
  }

  /** A new connection (e.g. the page's control connection changed: the offer names it). */
  reconnect(reason) {
    this._retry(reason);
  }

  _close() {
    if (this.pc) {
      try { this.pc.close(); } catch (e) { /* already closed */ }
      this.pc = null;
    }
  }

  /** The RTCPeerConnection configuration the server hands out: its ICE servers (TURN ones
   * with credentials minted for this connection, which expire: fetched on every connect) and
   * the ICE transport policy ("relay": only through the TURN server, as the server does). */
  async _rtcConfig() {
    try {
      const res = await apiFetch("/api/webrtc/config");
      if (res.ok) {
        const config = await res.json();
        return {
          iceServers: config.iceServers || [],
          iceTransportPolicy: config.iceTransportPolicy || "all",
        };
      }
    } catch (e) { /* server down: retried by the caller */ }
    return { iceServers: [] };
  }

  async _connect() {
    this._close();
    this._setState("connecting");
    this.connectStarted = performance.now();
    this.connectedAt = null;
    this.firstFrameMs = null; // from "connected" to this connection's first frame shown
    try {
      const pc = new RTCPeerConnection(await this._rtcConfig());
      this.pc = pc;
      pc.addTransceiver("video", { direction: "recvonly" });
      if (this.media) this.media.prepare(pc);
      pc.ontrack = (ev) => {
        // The robot's microphone comes in the video's stream (one msid, so the browser keeps
        // them in sync): the element plays both.
        if (ev.track.kind !== "video") return;
        // The operator must see now: ask for the smallest jitter buffer the browser allows.
        try {
          const ms = this.jitterBufferMs;
          if ("jitterBufferTarget" in ev.receiver) ev.receiver.jitterBufferTarget = ms;
          else if ("playoutDelayHint" in ev.receiver) ev.receiver.playoutDelayHint = ms / 1000;
        } catch (e) { /* not supported */ }
        this.video.srcObject = ev.streams[0] || new MediaStream([ev.track]);
        this.video.play().catch(() => {});
      };
      pc.onconnectionstatechange = () => {
        if (pc !== this.pc) return;
        const s = pc.connectionState;
        if (s === "connected") {
          this.attempt = 0;
          this.connectedAt = performance.now();
          this._setState("connected");
        } else if (s === "failed" || s === "closed") {
          this._retry(`connection ${s}`);
        } else if (s === "disconnected") {
          this._setState("reconnecting", "connection interrupted");
        }
      };
      await pc.setLocalDescription(await pc.createOffer());
      await waitForIce(pc, ICE_GATHER_TIMEOUT_MS);
      const fields = this.media ? await this.media.offerFields() : {};
      const res = await apiFetch(this.offerUrl, {
        method: "POST",
        headers: { "Content-Type": "application/json" },
        body: JSON.stringify({ ...fields, sdp: pc.localDescription.sdp, type: pc.localDescription.type }),
      });
      if (!res.ok) {
        let reason = `${res.status}`;
        try { reason = (await res.json()).detail || reason; } catch (e) { /* not JSON */ }
        throw new Error(`offer refused: ${reason}`);
      }
      const answer = await res.json();
      if (pc !== this.pc) return;
      await pc.setRemoteDescription({ sdp: answer.sdp, type: answer.type });
      this.viewer = answer.viewer;
      if (this.media) this.media.answered(pc, answer);
    } catch (err) {
      this._retry(String(err.message || err));
    }
  }

  _retry(reason) {
    if (this._stopped) return;
    this._close();
    const delay = RETRY_MS[Math.min(this.attempt, RETRY_MS.length - 1)];
    this.attempt += 1;
    this._setState("reconnecting", reason);
    clearTimeout(this._retryTimer);
    this._retryTimer = setTimeout(() => this._connect(), delay);
  }

  _check() {
    const now = performance.now();
    const cutoff = now - 2000;
    this._fpsWindow = this._fpsWindow.filter((t) => t >= cutoff);
    this.fps = this._fpsWindow.length >= 2
      ? (this._fpsWindow.length - 1) / ((this._fpsWindow.at(-1) - this._fpsWindow[0]) / 1000)
      : 0;
    if (this.state === "connected" && now - Math.max(this.lastFrameAt, this.connectStarted) > STALL_MS) {
      this._retry("no video for a while");
    }
  }

  _countFrames() {
    countFrames(this.video, (now, metadata) => this._frame(now, metadata), () => this._stopped);
  }

  _frame(now, metadata) {
    this.frames += 1;
    // The compositor's own count: above ``frames`` when callbacks were coalesced.
    if (metadata && metadata.presentedFrames !== undefined) {
      this.presentedFrames = metadata.presentedFrames;
    }
    this.frameTimes.push(performance.timeOrigin + now);
    if (this.frameTimes.length > 40000) this.frameTimes.splice(0, 10000);
    this.lastFrameAt = now;
    if (this.firstFrameMs === null && this.connectedAt) this.firstFrameMs = now - this.connectedAt;
    this._fpsWindow.push(now);
    for (const fn of this._frameListeners) {
      try { fn(now, metadata); } catch (e) { console.error(e); }
    }
  }
}

/** Calls ``onFrame(now, metadata)`` for every frame ``video`` presents, until ``stopped()``:
 * requestVideoFrameCallback, or where there is none the decoded-frame count's changes. */
export function countFrames(video, onFrame, stopped = () => false) {
  if (!("requestVideoFrameCallback" in HTMLVideoElement.prototype)) {
    let last = 0;
    const tick = () => {
      const q = video.getVideoPlaybackQuality ? video.getVideoPlaybackQuality() : null;
      const n = q ? q.totalVideoFrames : 0;
      for (let i = last; i < n; i++) onFrame(performance.now(), {});
      last = n;
      if (!stopped()) requestAnimationFrame(tick);
    };
    requestAnimationFrame(tick);
    return;
  }
  const cb = (now, metadata) => {
    onFrame(now, metadata);
    if (!stopped()) video.requestVideoFrameCallback(cb);
  };
  video.requestVideoFrameCallback(cb);
}

/** Resolves once ``pc`` has gathered its ICE candidates (or after ``timeoutMs``): the offer
 * or answer then carries them, and one HTTP request is the whole signalling. */
export function waitForIce(pc, timeoutMs) {
  if (pc.iceGatheringState === "complete") return Promise.resolve();
  return new Promise((resolve) => {
    const done = () => {
      if (pc.iceGatheringState === "complete") {
        pc.removeEventListener("icegatheringstatechange", done);
        resolve();
      }
    };
    pc.addEventListener("icegatheringstatechange", done);
    setTimeout(resolve, timeoutMs);
  });
}
