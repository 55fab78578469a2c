"""Two-way audio: the robot's microphone to every page, the driver's voice to the
robot's speaker, and the microphone ducked while the driver speaks (the robot has no echo
canceller, so without it the operator hears themself back).

Units throughout: samples are mono signed 16-bit at :data:`SAMPLE_RATE` (48 000 Hz), in frames
of :data:`FRAME_SAMPLES` (960 samples = 20 ms, one Opus packet each); levels are RMS in dBFS
(0 dBFS: a full-scale square wave; :data:`SILENCE_DBFS` for digital silence); times are in
seconds, capture times on ``time.time()``, the clock the cameras stamp their frames with.

- :class:`Microphone` (``TELESTITCH_MIC``): ``none``, ``demo`` (a short synthetic chime every
  two seconds), ``alsa:DEVICE``, ``pulse:SOURCE`` or ``file:PATH`` (a WAV, looped). One thread
  captures it with PyAV, ducks each frame and encodes it ONCE with Opus, whatever the number of
  pages; :class:`MicTrack` hands each page's sender those packets. The demo and a file play on
  the service's playback clock, the one the file cameras play on, so that a clip's sound and
  pictures are stamped alike (lip sync); a device's frames are stamped when captured.
- :class:`Speaker` (``TELESTITCH_SPEAKER``): ``none``, ``alsa:DEVICE``, ``pulse:SINK`` or
  ``file:PATH`` (a 48 kHz mono WAV that plays like a device: silence where no voice came, so
  sample n was "played" at ``started_at + n / 48000``). One thread writes it.
- Who may talk is :mod:`server.uplink`'s: only frames it lets through reach the speaker.

A dead microphone or speaker is a state (``failed: why``) in ``/api/status``, retried with
backoff; the video never waits for audio.
"""

from .microphone import Microphone, MicTrack
from .service import Audio, audio_metrics
from .sound import (
    DUCK_HOLD_S,
    FRAME_SAMPLES,
    SAMPLE_RATE,
    SILENCE_DBFS,
    Ducker,
    apply_gain,
    dbfs,
    demo_chime,
)
from .speaker import Speaker
from .uri import AudioSpec, parse_audio_uri

__all__ = [
    "DUCK_HOLD_S",
    "FRAME_SAMPLES",
    "SAMPLE_RATE",
    "SILENCE_DBFS",
    "Audio",
    "AudioSpec",
    "Ducker",
    "Microphone",
    "MicTrack",
    "Speaker",
    "apply_gain",
    "audio_metrics",
    "dbfs",
    "demo_chime",
    "parse_audio_uri",
]
