"""A real RTSP server for the tests: GStreamer's gst-rtsp-server serving one H.264 stream.

Run by the *system* Python (``/usr/bin/python3``, which has ``gi``; Debian packages
``gir1.2-gst-rtsp-server-1.0 gir1.2-gstreamer-1.0 python3-gi gstreamer1.0-plugins-base
gstreamer1.0-plugins-good gstreamer1.0-plugins-ugly``), never the project's venv:

    /usr/bin/python3 tests/server/rtsp_server.py --port 8554 [--image FRAME.jpg] [--fps 30]

serves ``rtsp://127.0.0.1:PORT/cam``: the JPEG image repeated at ``fps`` (or a moving test
pattern without ``--image``), encoded by x264 (zero latency, a key frame every 15 frames).
Prints ``READY <url>`` once it listens; stops on SIGTERM / SIGINT.
"""

from __future__ import annotations

import argparse
import signal
import sys


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("--port", type=int, required=True)
    p.add_argument("--image", help="a JPEG file to serve as every frame")
    p.add_argument("--size", default="640x480", help="test pattern size WxH")
    p.add_argument("--fps", type=int, default=30)
    p.add_argument("--mount", default="/cam")
    args = p.parse_args()

    import gi

    gi.require_version("Gst", "1.0")
    gi.require_version("GstRtspServer", "1.0")
    from gi.repository import GLib, Gst, GstRtspServer

    Gst.init(None)
    enc = (
        "x264enc tune=zerolatency speed-preset=ultrafast key-int-max=15 bitrate=3000 "
        "! video/x-h264,profile=constrained-baseline "
        "! rtph264pay name=pay0 pt=96 config-interval=1"
    )
    if args.image:
        source = (
            f'multifilesrc location="{args.image}" loop=true '
            f'caps="image/jpeg,framerate={args.fps}/1" ! jpegdec ! videoconvert '
            "! video/x-raw,format=I420"
        )
    else:
        w, h = args.size.split("x")
        source = (
            f"videotestsrc is-live=true pattern=ball "
            f"! video/x-raw,width={w},height={h},framerate={args.fps}/1 ! videoconvert "
            "! video/x-raw,format=I420"
        )
    factory = GstRtspServer.RTSPMediaFactory()
    factory.set_launch(f"( {source} ! {enc} )")
    factory.set_shared(True)
    server = GstRtspServer.RTSPServer()
    server.set_address("127.0.0.1")
    server.set_service(str(args.port))
    server.get_mount_points().add_factory(args.mount, factory)
    if server.attach(None) == 0:
        print(f"cannot listen on port {args.port}", file=sys.stderr, flush=True)
        return 1
    loop = GLib.MainLoop()
    for sig in (signal.SIGTERM, signal.SIGINT):
        GLib.unix_signal_add(GLib.PRIORITY_DEFAULT, sig, loop.quit)
    print(f"READY rtsp://127.0.0.1:{args.port}{args.mount}", flush=True)
    loop.run()
    return 0


if __name__ == "__main__":
    sys.exit(main())
