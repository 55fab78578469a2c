// Continuous driving from any input: each source (a finger on the video, the joystick, the
// keyboard, a gamepad) sets its wish {linear, angular} while active and null when let go.
// The newest active wish is sent at once, a change of it within 20 ms, and the same wish again
// every 50 ms (20 Hz) while held; when the last source lets go, one `stop` is sent.

const PERIOD_MS = 50;
const MIN_GAP_MS = 20; // changes: at most 50 messages/s (the server allows 60)

export class DriveMixer extends EventTarget {
  /** @param {import("./control.js").ControlClient} control */
  constructor(control) {
    super();
    this.control = control;
    this.wishes = new Map(); // source -> {linear, angular, at}
    this.halted = new Set(); // sources ignored until they let go (after STOP)
    this.current = null; // {source, linear, angular} being sent
    this.lastDriveAt = 0;
    this.refusedAt = 0;
    this.drove = false; // drive messages were sent since the last stop
    this._timer = null;
  }

  /** The wish of ``source`` ({linear, angular} in m/s and rad/s), or null: let go. */
  set(source, wish) {
    if (wish === null) {
      this.halted.delete(source);
      if (!this.wishes.delete(source)) return;
    } else {
      if (this.halted.has(source)) return;
      const old = this.wishes.get(source);
      // Only a change is news: a source repeating its wish (a polled gamepad) keeps its age,
      // so it does not take over from another source that changed since.
      if (old && old.linear === wish.linear && old.angular === wish.angular) return;
      this.wishes.set(source, { linear: wish.linear, angular: wish.angular, at: performance.now() });
    }
    this._pump();
  }

  /** STOP: forget every wish; the sources held now are ignored until released. */
  halt() {
    for (const source of this.wishes.keys()) this.halted.add(source);
    this.wishes.clear();
    this.current = null;
    this.drove = false;
    clearTimeout(this._timer);
    this._timer = null;
    this._emit();
  }

  get active() {
    return this.wishes.size > 0;
  }

  _newest() {
    let best = null;
    for (const [source, w] of this.wishes) {
      if (!best || w.at >= best.at) best = { source, ...w };
    }
    return best;
  }

  _pump() {
    clearTimeout(this._timer);
    this._timer = null;
    const wish = this._newest();
    if (!wish) {
      if (this.current) {
        this.current = null;
        // Only a page that was driving stops the robot on letting go: a viewer's touch must
        // not stop someone else's drive (STOP, the button, always does).
        if (this.drove) this.control.stop();
        this.drove = false;
        this._emit();
      }
      return;
    }
    const now = performance.now();
    const since = now - this.lastDriveAt;
    const cur = this.current;
    const changed = !cur || cur.source !== wish.source || cur.linear !== wish.linear ||
      cur.angular !== wish.angular;
    // The first wish goes at once; a change after MIN_GAP_MS; the same wish every PERIOD_MS.
    const wait = !cur ? 0 : (changed ? MIN_GAP_MS : PERIOD_MS) - since;
    let next = wait;
    if (wait <= 1) {
      this.current = wish;
      this.lastDriveAt = now;
      if (this.control.drive(wish.linear, wish.angular)) {
        this.drove = true;
      } else if (now - this.refusedAt > 1500) {
        this.refusedAt = now;
        this.dispatchEvent(new CustomEvent("refused", { detail: this.control.whyNot() }));
      }
      this._emit();
      next = PERIOD_MS;
    }
    this._timer = setTimeout(() => this._pump(), next);
  }

  _emit() {
    this.dispatchEvent(new Event("change"));
  }
}

/** The speed scale (0.1-1) that keys, gamepad and the GUI joystick use at full deflection. */
export const speed = { value: 0.6 };

/** Arrows / WASD drive while held; space = stop. */
export class KeyboardDrive {
  constructor(mixer, { onStop } = {}) {
    this.mixer = mixer;
    this.onStop = onStop || (() => {});
    this.down = new Set();
    const KEYS = {
      ArrowUp: "f", KeyW: "f", ArrowDown: "b", KeyS: "b",
      ArrowLeft: "l", KeyA: "l", ArrowRight: "r", KeyD: "r",
    };
    const typing = (ev) => {
      const t = ev.target;
      return t && (t.tagName === "INPUT" || t.tagName === "TEXTAREA" || t.isContentEditable) &&
        t.type !== "range";
    };
    window.addEventListener("keydown", (ev) => {
      if (typing(ev) || ev.ctrlKey || ev.metaKey || ev.altKey) return;
      if (ev.code === "Space") {
        ev.preventDefault();
        this.down.clear();
        this.onStop();
        return;
      }
      const k = KEYS[ev.code];
      if (!k) return;
      ev.preventDefault();
      if (ev.repeat && this.down.has(k)) return;
      this.down.add(k);
      this._update();
    });
    window.addEventListener("keyup", (ev) => {
      const k = KEYS[ev.code];
      if (!k) return;
      this.down.delete(k);
      this._update();
    });
    // A key released while the page is not focused never sends keyup: let go of all.
    const letGo = () => { this.down.clear(); this._update(); };
    window.addEventListener("blur", letGo);
    document.addEventListener("visibilitychange", () => { if (document.hidden) letGo(); });
  }

  _update() {
    if (!this.down.size) {
      this.mixer.set("keys", null);
      return;
    }
    const { max_linear: ml, max_angular: ma } = this.mixer.control.limits;
    const f = (this.down.has("f") ? 1 : 0) - (this.down.has("b") ? 1 : 0);
    const t = (this.down.has("l") ? 1 : 0) - (this.down.has("r") ? 1 : 0);
    this.mixer.set("keys", { linear: f * ml * speed.value, angular: t * ma * speed.value });
  }
}

/** Gamepad API: left stick drives (up = forward, left = turn left), button 0 (A) = stop. */
export class GamepadDrive {
  constructor(mixer, { onStop, deadzone = 0.15 } = {}) {
    this.mixer = mixer;
    this.onStop = onStop || (() => {});
    this.deadzone = deadzone;
    this.connected = false;
    this._stopWasDown = false;
    this._timer = null;
    window.addEventListener("gamepadconnected", () => this._run());
    window.addEventListener("gamepaddisconnected", () => this._poll());
    if (this._pads().length) this._run();
  }

  _pads() {
    if (!navigator.getGamepads) return [];
    return [...navigator.getGamepads()].filter((p) => p && p.connected);
  }

  _run() {
    if (!this._timer) this._timer = setInterval(() => this._poll(), 20);
  }

  _poll() {
    const pads = this._pads();
    this.connected = pads.length > 0;
    if (!pads.length) {
      clearInterval(this._timer);
      this._timer = null;
      this.mixer.set("gamepad", null);
      return;
    }
    let stop = false;
    let wish = null;
    for (const pad of pads) {
      if (pad.buttons[0] && pad.buttons[0].pressed) stop = true;
      const x = pad.axes[0] || 0;
      const y = pad.axes[1] || 0;
      const r = Math.hypot(x, y);
      if (r > this.deadzone && !wish) {
        // Rescale past the dead zone so small deflections give small speeds.
        const k = Math.min(1, (r - this.deadzone) / (1 - this.deadzone)) / r;
        const { max_linear: ml, max_angular: ma } = this.mixer.control.limits;
        wish = { linear: -y * k * ml * speed.value, angular: -x * k * ma * speed.value };
      }
    }
    if (stop && !this._stopWasDown) this.onStop(); // halts the stick until it is centred
    this._stopWasDown = stop;
    if (!stop) this.mixer.set("gamepad", wish);
  }
}
