// The TVUI's gestures on the video (pointer events: mouse, pen and touch alike).
//  - TAP (short, little movement): `goto {u, v}` at the touched video pixel; the server turns
//    a floor point into a goal, an FF point into a turn to face it, and refuses the sky.
//  - PRESS AND DRAG: drive while the finger is down, from the press point: up/down =
//    forward/back speed, left/right = turn, full speed at DRAG_FULL of the screen; `stop` on
//    release or cancel. Held still, the drive (zero) is still re-sent at 20 Hz.

import { clientToVideo } from "./videomap.js";

const TAP_MS = 280;
const TAP_PX = { mouse: 8, pen: 10, touch: 14 };
const DEAD = 0.08; // share of the full-speed distance that still means 0

function shape(t) {
  const a = Math.abs(t);
  if (a <= DEAD) return 0;
  return Math.sign(t) * Math.min(1, (a - DEAD) / (1 - DEAD));
}

export class TouchDrive {
  /**
   * @param {HTMLElement} surface the element over the video that takes the pointer
   * @param {{video: HTMLVideoElement, control: any, mixer: any, overlay: any}} app
   */
  constructor(surface, app) {
    this.surface = surface;
    this.app = app;
    this.id = null;
    this.mode = null; // "pending" (may still be a tap) | "drag"
    this.start = null;
    this.taps = 0;
    surface.addEventListener("pointerdown", (e) => this._down(e));
    surface.addEventListener("pointermove", (e) => this._move(e));
    surface.addEventListener("pointerup", (e) => this._up(e));
    surface.addEventListener("pointercancel", (e) => this._cancel(e));
    surface.addEventListener("lostpointercapture", (e) => this._cancel(e));
    surface.addEventListener("contextmenu", (e) => e.preventDefault()); // long press
  }

  /** Pixels of drag for full speed (about a thumb's comfortable reach). */
  get fullPx() {
    return Math.max(90, Math.min(220, 0.28 * Math.min(window.innerWidth, window.innerHeight)));
  }

  _down(e) {
    if (this.id !== null || !e.isPrimary || (e.pointerType === "mouse" && e.button !== 0)) return;
    e.preventDefault();
    try { this.surface.setPointerCapture(e.pointerId); } catch (err) { /* synthetic */ }
    this.id = e.pointerId;
    this.mode = "pending";
    this.start = { x: e.clientX, y: e.clientY, t: e.timeStamp, type: e.pointerType };
    this.last = { x: e.clientX, y: e.clientY };
    clearTimeout(this._hold);
    this._hold = setTimeout(() => { if (this.mode === "pending") this._drag(); }, TAP_MS);
  }

  _move(e) {
    if (e.pointerId !== this.id) return;
    e.preventDefault();
    this.last = { x: e.clientX, y: e.clientY };
    if (this.mode === "pending") {
      const d = Math.hypot(e.clientX - this.start.x, e.clientY - this.start.y);
      if (d > (TAP_PX[this.start.type] ?? 10)) this._drag();
    } else if (this.mode === "drag") {
      this._update();
    }
  }

  _up(e) {
    if (e.pointerId !== this.id) return;
    e.preventDefault();
    const mode = this.mode;
    const tap = mode === "pending" && e.timeStamp - this.start.t < TAP_MS;
    this._end();
    if (tap) this._tap(e.clientX, e.clientY);
  }

  _cancel(e) {
    if (e.pointerId !== this.id) return;
    this._end();
  }

  _end() {
    clearTimeout(this._hold);
    this.id = null;
    this.mode = null;
    this.app.mixer.set("touch", null); // the mixer sends `stop` if this was driving
    this.app.overlay.marks.setDrag(null);
  }

  _drag() {
    this.mode = "drag";
    clearTimeout(this._hold);
    this._update();
  }

  _update() {
    const { control, mixer, overlay } = this.app;
    const { max_linear: ml, max_angular: ma } = control.limits;
    const full = this.fullPx;
    const lin = shape((this.start.y - this.last.y) / full) * ml;
    const ang = shape((this.start.x - this.last.x) / full) * ma;
    mixer.set("touch", { linear: lin, angular: ang });
    const turn = ang > 0 ? "⟲" : ang < 0 ? "⟳" : "";
    overlay.marks.setDrag({
      x0: this.start.x,
      y0: this.start.y,
      x: this.last.x,
      y: this.last.y,
      label: `${lin >= 0 ? "▲" : "▼"} ${Math.abs(lin).toFixed(2)} m/s  ${turn} ${Math.abs(ang).toFixed(2)} rad/s`,
    });
  }

  _tap(x, y) {
    const { video, control, overlay } = this.app;
    const size = control.state ? control.state.video : null;
    const p = clientToVideo(video, x, y, size);
    if (!p) {
      overlay.toast("No video yet: wait for the picture, then tap the floor", "warn");
      return;
    }
    if (!p.inside) {
      overlay.toast("Tap inside the video: the floor to go there, higher up to turn", "warn");
      return;
    }
    this.taps += 1;
    this.lastTap = { u: p.u, v: p.v, at: Date.now() };
    const sent = control.goto(p.u, p.v);
    overlay.marks.setTap(p.u, p.v, sent);
    if (!sent) overlay.toast(control.whyNot() || "Not driving", "warn");
  }
}
