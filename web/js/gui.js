// The GUI's on-screen joystick and speed slider. The knob's deflection from the centre drives
// (up = forward, left = turn left) at up to the slider's share of the server's limits.

import { speed } from "./drive.js";

const DEAD = 0.1;

export class Joystick {
  /**
   * @param {HTMLElement} base the round pad
   * @param {HTMLElement} knob the knob inside it
   * @param {{control: any, mixer: any}} app
   */
  constructor(base, knob, app) {
    this.base = base;
    this.knob = knob;
    this.app = app;
    this.id = null;
    base.addEventListener("pointerdown", (e) => this._down(e));
    base.addEventListener("pointermove", (e) => this._move(e));
    base.addEventListener("pointerup", (e) => this._end(e));
    base.addEventListener("pointercancel", (e) => this._end(e));
    base.addEventListener("lostpointercapture", (e) => this._end(e));
    base.addEventListener("contextmenu", (e) => e.preventDefault());
  }

  _down(e) {
    if (this.id !== null || (e.pointerType === "mouse" && e.button !== 0)) return;
    e.preventDefault();
    try { this.base.setPointerCapture(e.pointerId); } catch (err) { /* synthetic */ }
    this.id = e.pointerId;
    this.base.classList.add("held");
    this._at(e);
  }

  _move(e) {
    if (e.pointerId !== this.id) return;
    e.preventDefault();
    this._at(e);
  }

  _end(e) {
    if (e.pointerId !== this.id) return;
    this.id = null;
    this.base.classList.remove("held");
    this.knob.style.transform = "";
    this.app.mixer.set("joystick", null);
  }

  _at(e) {
    const r = this.base.getBoundingClientRect();
    const radius = r.width / 2 - this.knob.offsetWidth / 4;
    let dx = e.clientX - (r.left + r.width / 2);
    let dy = e.clientY - (r.top + r.height / 2);
    const d = Math.hypot(dx, dy);
    if (d > radius) {
      dx *= radius / d;
      dy *= radius / d;
    }
    this.knob.style.transform = `translate(${dx}px, ${dy}px)`;
    const nx = dx / radius;
    const ny = dy / radius;
    const n = Math.hypot(nx, ny);
    const k = n <= DEAD ? 0 : Math.min(1, (n - DEAD) / (1 - DEAD)) / n;
    const { max_linear: ml, max_angular: ma } = this.app.control.limits;
    this.app.mixer.set("joystick", {
      linear: -ny * k * ml * speed.value,
      angular: -nx * k * ma * speed.value,
    });
  }
}

/** The speed slider (10-100 % of the limits) for joystick, keys and gamepad. */
export function speedSlider(input, label, control, detail = null) {
  const show = () => {
    speed.value = Number(input.value) / 100;
    const ml = control.limits.max_linear * speed.value;
    label.textContent = `Speed ${input.value}%`;
    if (detail) detail.textContent = `up to ${ml.toFixed(2)} m/s`;
  };
  input.addEventListener("input", show);
  control.addEventListener("change", show);
  show();
}
