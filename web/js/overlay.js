// The status overlay: connection, fps, latency (when the probe is on) and the cameras' state.

export class Overlay {
  constructor(root) {
    this.root = root;
    this.el = {
      conn: root.querySelector("#conn"),
      fps: root.querySelector("#fps"),
      latency: root.querySelector("#latency"),
      cameras: root.querySelector("#cameras"),
    };
  }

  connection(state, detail) {
    const el = this.el.conn;
    el.textContent = detail ? `${state}: ${detail}` : state;
    el.className = "pill " + (state === "connected" ? "good" : state === "connecting" ? "" : "bad");
  }

  watch(stream, probe) {
    setInterval(() => {
      this.el.fps.textContent = `${stream.fps.toFixed(1)} fps`;
      if (probe.enabled) {
        const p50 = probe.percentile(0.5);
        this.el.latency.hidden = false;
        this.el.latency.textContent = p50 === null ? "latency –" : `${Math.round(p50)} ms`;
      }
    }, 500);
    const poll = async () => {
      try {
        const s = await (await fetch("/api/status", { cache: "no-store" })).json();
        this.cameras(s.cameras);
      } catch (e) {
        this.el.cameras.textContent = "server unreachable";
        this.el.cameras.className = "pill bad";
      }
    };
    poll();
    setInterval(poll, 2000);
  }

  cameras(cameras) {
    const parts = [];
    let worst = "good";
    for (const [name, c] of Object.entries(cameras || {})) {
      parts.push(`${name.toUpperCase()} ${c.state}`);
      if (c.state !== "live") worst = c.state === "failed" ? "bad" : worst === "bad" ? "bad" : "warn";
    }
    this.el.cameras.textContent = parts.join(" · ");
    this.el.cameras.className = `pill ${worst}`;
    const errors = Object.entries(cameras || {}).filter(([, c]) => c.error);
    this.el.cameras.title = errors.map(([n, c]) => `${n}: ${c.error}`).join("\n");
  }
}
