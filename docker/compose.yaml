# telestitch with two V4L2 cameras: FF (forward wide-angle) on /dev/video0, DF (downward
# fisheye) on /dev/video2.
#
#   docker compose -f docker/compose.yaml up --build -d
#   docker compose -f docker/compose.yaml run --rm telestitch serve --check
#
# Then open http://ROBOT:8080/ . All settings: README.md, "Configuration reference".
name: telestitch

services:
  telestitch:
    build:
      context: ..
      dockerfile: Dockerfile
    image: telestitch:latest
    restart: unless-stopped
    # WebRTC media travels over ephemeral UDP ports chosen per viewer, which cannot be
    # published with `ports:`. Host networking lets LAN browsers reach them directly; without
    # it (e.g. `ports: ["8080:8080"]`), remote viewers need a TURN server (TELESTITCH_ICE_SERVERS).
    network_mode: host
    devices:
      - /dev/video0:/dev/video0
      - /dev/video2:/dev/video2
      # The robot's sound card, for TELESTITCH_MIC / TELESTITCH_SPEAKER=alsa:... below:
      # - /dev/snd:/dev/snd
    # The devices keep the host's group; the image's user is in the container's video group
    # (GID 44) and audio group (GID 29). Set VIDEO_GID (AUDIO_GID) if the host's group has
    # another GID:
    #   VIDEO_GID=$(stat -c %g /dev/video0) docker compose -f docker/compose.yaml up -d
    group_add:
      - "${VIDEO_GID:-44}"
      # - "${AUDIO_GID:-29}"
    environment:
      TELESTITCH_FF: v4l2:/dev/video0
      TELESTITCH_DF: v4l2:/dev/video2
      TELESTITCH_WIDTH: "1280"
      TELESTITCH_HEIGHT: "720"
      TELESTITCH_FPS: "30"
      TELESTITCH_V4L2_FORMAT: mjpeg
      TELESTITCH_PORT: "8080"
      TELESTITCH_LOG_LEVEL: info
      # Sound (README: "Sound, and the operator on the robot's screen"). Off here: a robot's
      # own microphone and speaker need /dev/snd (above), e.g.
      #   TELESTITCH_MIC: alsa:default
      #   TELESTITCH_SPEAKER: alsa:default
      # or the host's PulseAudio: its socket as a volume (below) and
      #   PULSE_SERVER: unix:/run/pulse/native
      #   TELESTITCH_MIC: pulse:default
      #   TELESTITCH_SPEAKER: pulse:default
      TELESTITCH_MIC: none
      TELESTITCH_SPEAKER: none
      # For operators outside the LAN (JSON list):
      # TELESTITCH_ICE_SERVERS: '[{"urls": "turn:turn.example.org:3478", "username": "robot", "credential": "secret"}]'
    volumes:
      - telestitch-state:/var/lib/telestitch
      # The host's PulseAudio socket (its user's, here uid 1000), for pulse:... above:
      # - /run/user/1000/pulse/native:/run/pulse/native
    # The stitching worker and demo renderer exchange frames through /dev/shm (Docker's
    # default is 64 MB; large output sizes need more).
    shm_size: 256m

volumes:
  telestitch-state:
