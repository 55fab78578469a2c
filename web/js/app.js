// What both pages share: the video (stream.js), the latency probe, the control channel, the
// drive mixer with keyboard and gamepad, the overlay, the STOP button, and the robot's sound
// with the driver's Talk and Camera buttons (talk.js). Each page adds its
// own way of driving (tvui.js: touching the video; gui.js: joystick and speed slider).

import { VideoStream } from "./stream.js";
import { LatencyProbe } from "./latency.js";
import { Overlay } from "./overlay.js";
import { ControlClient, adoptUrlToken } from "./control.js";
import { DriveMixer, GamepadDrive, KeyboardDrive } from "./drive.js";
import { Talk } from "./talk.js";

export function boot() {
  const params = new URLSearchParams(window.location.search);
  const token = adoptUrlToken(); // strips #token= from the address bar
  const video = document.getElementById("video");
  const overlay = new Overlay(document.getElementById("overlay"), {
    canvas: document.getElementById("marks"),
    video,
  });
  const viewOnly = params.get("view") === "1";
  const control = new ControlClient({ view: viewOnly, token });
  const bar = document.querySelector(".hud-left");
  const talk = new Talk({ video, control, bar, viewOnly });
  talk.addEventListener("error", (ev) => overlay.toast(ev.detail, "bad"));
  const jitter = params.has("jitter") ? Number(params.get("jitter")) : 0;
  const stream = new VideoStream(video, {
    onState: (s, detail) => overlay.connection(s, detail),
    jitterBufferMs: Number.isFinite(jitter) ? jitter : 0,
    media: talk,
  });
  talk.attach(stream);
  const probe = new LatencyProbe(video, { force: params.get("probe") === "1" });
  overlay.watch(stream, probe);

  const mixer = new DriveMixer(control);
  overlay.control(control);
  mixer.addEventListener("refused", (ev) => overlay.toast(ev.detail, "warn"));

  /** STOP from any input: forget every held input and send `stop` at once. */
  const stopNow = () => {
    mixer.halt();
    if (!control.stop()) overlay.toast("Control is not connected: STOP could not be sent", "bad");
    document.body.classList.add("stopped");
    setTimeout(() => document.body.classList.remove("stopped"), 400);
  };
  const stopButton = document.getElementById("stop");
  let stopAt = 0;
  stopButton.addEventListener("pointerdown", (ev) => {
    ev.preventDefault();
    stopAt = performance.now();
    stopNow();
  });
  stopButton.addEventListener("click", () => {
    if (performance.now() - stopAt > 600) stopNow(); // keyboard / assistive "click"
  });
  const keyboard = new KeyboardDrive(mixer, { onStop: stopNow });
  const gamepad = new GamepadDrive(mixer, { onStop: stopNow });
  window.addEventListener("pagehide", () => mixer.halt());

  const app = { stream, probe, overlay, control, mixer, keyboard, gamepad, stopNow, video, talk };
  window.telestitch = app;
  stream.start();
  probe.start();
  control.start();
  return app;
}
