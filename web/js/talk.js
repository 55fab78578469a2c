// The page's audio and camera, on the video's own peer connection (stream.js's
// ``media``):
// - every page receives the robot's microphone; it starts muted (browsers block autoplay
//   with sound) and the Unmute button turns it on;
// - the driver's page has Talk (hold it to talk, or tap it to toggle) and Camera (its camera
//   on the robot's screen). The browser's microphone is opened with echo cancellation and
//   noise suppression. Both are sent only while this page drives and the server said it
//   takes them (the answer's ``uplink``); the server checks it again (server/uplink.py).
// - a view-only page (?view=1) offers to receive only: it never sends media.
// The space key keeps meaning STOP: it never toggles Talk.

const HOLD_MS = 350; // a press this long is push-to-talk (released: silent); shorter toggles
const HELLO_WAIT_MS = 2000; // the offer waits this long for the control socket's client id
const NAME_KEY = "telestitch.name";
const VOICE = { echoCancellation: true, noiseSuppression: true, autoGainControl: true };
const CAMERA = { width: { ideal: 640 }, height: { ideal: 480 }, frameRate: { ideal: 15 } };

/** The operator's name for the robot's screen: ``?name=`` once, then kept. */
function operatorName() {
  const given = new URLSearchParams(window.location.search).get("name");
  try {
    if (given) window.localStorage.setItem(NAME_KEY, given);
    return given || window.localStorage.getItem(NAME_KEY);
  } catch (e) {
    return given;
  }
}

function button(parent, label, title) {
  const b = document.createElement("button");
  b.type = "button";
  b.className = "btn media";
  b.textContent = label;
  b.title = title;
  b.setAttribute("aria-pressed", "false");
  parent.appendChild(b);
  return b;
}

export class Talk extends EventTarget {
  /**
   * @param {{video: HTMLVideoElement, control: import("./control.js").ControlClient,
   *   bar: HTMLElement, viewOnly: boolean}} options bar: where the buttons go.
   */
  constructor({ video, control, bar, viewOnly }) {
    super();
    this.video = video;
    this.control = control;
    this.viewOnly = viewOnly;
    this.name = operatorName();
    this.stream = null; // the VideoStream, set by attach()
    this.audioTx = null;
    this.cameraTx = null;
    this.uplink = null; // the answer's {talk, camera, why}
    this.boundClient = null; // the control connection the offer named
    this.mic = null; // the browser's microphone track, once opened
    this.camera = null;
    this.talking = false;
    this.latched = false;
    this.unmute = button(bar, "Unmute", "Hear the robot's microphone");
    this.unmute.addEventListener("click", () => this.setMuted(!this.video.muted));
    if (!viewOnly) {
      this.talk = button(bar, "Talk", "Hold to talk, or tap to talk until tapped again");
      this.cam = button(bar, "Camera", "Show your camera on the robot's screen");
      this._wireTalk();
      this.cam.addEventListener("click", () => this.setCamera(!this.camera));
      control.addEventListener("change", () => this._update());
    }
    this._update();
  }

  // ------------------------------------------------------------------ stream.js's media

  attach(stream) {
    this.stream = stream;
  }

  prepare(pc) {
    this.uplink = null;
    if (this.viewOnly) {
      pc.addTransceiver("audio", { direction: "recvonly" });
      this.audioTx = this.cameraTx = null;
      return;
    }
    this.audioTx = pc.addTransceiver("audio", { direction: "sendrecv" });
    this.cameraTx = pc.addTransceiver("video", { direction: "sendonly" });
  }

  async offerFields() {
    if (this.viewOnly) return {};
    const until = performance.now() + HELLO_WAIT_MS;
    while (!this.control.you && performance.now() < until) {
      await new Promise((r) => setTimeout(r, 50));
    }
    this.boundClient = this.control.you;
    const fields = { client: this.boundClient };
    if (this.name) fields.name = this.name.slice(0, 40);
    return fields;
  }

  answered(pc, answer) {
    this.uplink = answer.uplink || null;
    this._update();
  }

  // ------------------------------------------------------------------ controls

  setMuted(muted) {
    this.video.muted = muted;
    if (!muted) this.video.play().catch(() => {});
    this._update();
  }

  /** Why this page cannot talk (or send its camera) now; null when it can. */
  whyNot(kind) {
    if (this.viewOnly) return "View-only page";
    if (!this.control.isDriver) return "Only the driver can talk or show their camera";
    if (!this.uplink) return "The video is not connected";
    return this.uplink[kind] ? null : this.uplink.why || "The robot does not take it";
  }

  async setTalking(on, latched = false) {
    this.latched = on && latched;
    if (on && this.whyNot("talk")) on = false;
    this.talking = on;
    this._update();
    if (!on) {
      if (this.audioTx) await this.audioTx.sender.replaceTrack(null);
      return;
    }
    try {
      if (!this.mic || this.mic.readyState === "ended") {
        const media = await navigator.mediaDevices.getUserMedia({ audio: VOICE });
        this.mic = media.getAudioTracks()[0];
      }
      // Released (or the role lost) while the microphone was opening: send nothing.
      if (this.talking && this.audioTx) await this.audioTx.sender.replaceTrack(this.mic);
    } catch (err) {
      this.talking = false;
      this._update();
      this.dispatchEvent(new CustomEvent("error", { detail: `Microphone: ${err.message || err}` }));
    }
  }

  async setCamera(on) {
    if (on && this.whyNot("camera")) on = false;
    if (!on) {
      if (this.cameraTx) await this.cameraTx.sender.replaceTrack(null);
      if (this.camera) this.camera.stop();
      this.camera = null;
      this._update();
      return;
    }
    try {
      const media = await navigator.mediaDevices.getUserMedia({ video: CAMERA });
      this.camera = media.getVideoTracks()[0];
      if (this.cameraTx) await this.cameraTx.sender.replaceTrack(this.camera);
    } catch (err) {
      this.dispatchEvent(new CustomEvent("error", { detail: `Camera: ${err.message || err}` }));
    }
    this._update();
  }

  _wireTalk() {
    const b = this.talk;
    let downAt = 0;
    let wasLatched = false;
    b.addEventListener("pointerdown", (ev) => {
      if (ev.pointerType === "mouse" && ev.button !== 0) return;
      ev.preventDefault();
      try { b.setPointerCapture(ev.pointerId); } catch (e) { /* synthetic */ }
      downAt = performance.now();
      wasLatched = this.talking && this.latched;
      if (!wasLatched) this.setTalking(true);
    });
    const up = () => {
      if (!downAt) return;
      const held = performance.now() - downAt;
      downAt = 0;
      if (wasLatched || held >= HOLD_MS) this.setTalking(false); // a toggle off, or let go
      else if (this.talking) this.latched = true; // a tap: keep talking until the next one
    };
    b.addEventListener("pointerup", up);
    b.addEventListener("pointercancel", up);
    b.addEventListener("lostpointercapture", up);
    b.addEventListener("contextmenu", (ev) => ev.preventDefault());
    // Enter or an assistive "click" (detail 0: no pointer) toggles. Space never reaches
    // here: the drive keys take it as STOP (drive.js prevents its default on keydown).
    b.addEventListener("click", (ev) => {
      if (ev.detail === 0) this.setTalking(!this.talking, true);
    });
  }

  _update() {
    this.unmute.textContent = this.video.muted ? "Unmute" : "Mute";
    this.unmute.setAttribute("aria-pressed", String(!this.video.muted));
    if (this.viewOnly) return;
    // A page that stops driving (or whose answer refused it) stops sending at once.
    if (this.talking && this.whyNot("talk")) this.setTalking(false);
    if (this.camera && this.whyNot("camera")) this.setCamera(false);
    // A new control connection has a new id (or the offer went before the first one was
    // known): the next offer must name it.
    const you = this.control.you;
    if (this.uplink && you && you !== this.boundClient && this.stream) {
      this.boundClient = you;
      this.stream.reconnect("the control connection changed");
    }
    const talkWhy = this.whyNot("talk");
    this.talk.disabled = Boolean(talkWhy);
    this.talk.title = talkWhy || "Hold to talk, or tap to talk until tapped again";
    this.talk.setAttribute("aria-pressed", String(this.talking));
    this.talk.classList.toggle("on", this.talking);
    const camWhy = this.whyNot("camera");
    this.cam.disabled = Boolean(camWhy) && !this.camera;
    this.cam.title = camWhy || "Show your camera on the robot's screen";
    this.cam.setAttribute("aria-pressed", String(Boolean(this.camera)));
    this.cam.classList.toggle("on", Boolean(this.camera));
  }
}
