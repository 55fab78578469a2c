// The robot's own screen (/robot): the driver's camera full screen over WebRTC (the offer asks
// for ``show: "face"``), and the driver's name or "nobody is driving" from /api/face. It
// offers to receive video only: it never sends media.

import { apiFetch } from "./control.js";
import { VideoStream } from "./stream.js";

const POLL_MS = 1000;

/** The robot screen's part in stream.js's connection: it asks for the driver's camera. */
const FACE = {
  prepare() {},
  offerFields: async () => ({ show: "face" }),
  answered() {},
};

export class RobotScreen {
  constructor({ video, name, idle }) {
    this.video = video;
    this.nameEl = name;
    this.idleEl = idle;
    this.face = null; // the newest /api/face
    this.stream = new VideoStream(video, { media: FACE });
    this.stream.start();
    this._poll();
    setInterval(() => this._poll(), POLL_MS);
  }

  async _poll() {
    try {
      const res = await apiFetch("/api/face");
      if (res.ok) this.face = await res.json();
    } catch (e) {
      this.face = null; // the robot's service is restarting: say nothing is known
    }
    const driver = this.face && this.face.driver;
    this.nameEl.textContent = driver ? `${driver} is driving` : "nobody is driving";
    const camera = Boolean(this.face && this.face.camera);
    this.idleEl.hidden = camera;
    this.idleEl.textContent = driver ? `${driver}'s camera is off` : "nobody is driving";
  }
}
