# telestitch: the live service (WebRTC video, REST) in a slim Python image.
#
#   docker build -t telestitch .
#   docker run --rm --network host telestitch                  # the embedded demo
#   docker run --rm --network host --device /dev/video0 --device /dev/video2 \
#       -e TELESTITCH_FF=v4l2:/dev/video0 -e TELESTITCH_DF=v4l2:/dev/video2 telestitch
#   docker run --rm telestitch serve --check                  # check the settings and cameras
#
# More (compose, RTSP, networking, troubleshooting): README.md, section "Docker".
FROM python:3.11-slim-bookworm

# No system packages: the opencv-python-headless, PyAV (its own FFmpeg), numpy and aiortc
# wheels carry their libraries and need only glibc, libstdc++ and zlib, which the base has.
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    TELESTITCH_STATE_DIR=/var/lib/telestitch

# The exact dependencies of the lock (every file checked against its hash), then the package
# itself with nothing resolved (the same two steps as scripts/setup.sh), not editable: the
# sources are removed once installed; web/ ships inside the package.
COPY requirements/runtime.lock /tmp/telestitch/requirements/runtime.lock
RUN pip install --no-cache-dir --require-hashes --no-deps -r /tmp/telestitch/requirements/runtime.lock
COPY pyproject.toml README.md /tmp/telestitch/
COPY stitching /tmp/telestitch/stitching
COPY server /tmp/telestitch/server
COPY bench /tmp/telestitch/bench
COPY web /tmp/telestitch/web
RUN pip install --no-cache-dir --no-deps --no-build-isolation /tmp/telestitch \
    && pip check \
    && rm -rf /tmp/telestitch

# A non-root user in the video and audio groups (V4L2 cameras and ALSA sound cards passed
# with --device), owning the state directory (the saved alignment model) before it becomes a
# volume.
RUN useradd --system --no-log-init --uid 10001 --user-group --groups video,audio \
        --home-dir /var/lib/telestitch --shell /usr/sbin/nologin telestitch \
    && mkdir -p /var/lib/telestitch \
    && chown telestitch:telestitch /var/lib/telestitch
VOLUME ["/var/lib/telestitch"]
# Numeric, and without a group: Docker then adds the user's supplementary groups (video, audio).
USER 10001
WORKDIR /var/lib/telestitch

# HTTP (page, REST, WebRTC signalling). WebRTC media goes over ephemeral UDP ports: run with
# --network host on a LAN, or give the operators a TURN server (README: "WebRTC networking").
EXPOSE 8080
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["telestitch", "health"]

# Any telestitch command: `serve` (the demo when no camera is configured), `serve --check`,
# `align`, `stitch`, `bench`.
ENTRYPOINT ["telestitch"]
CMD ["serve"]
