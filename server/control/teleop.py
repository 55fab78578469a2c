"""Teleoperation in the service: the robot driver chosen in settings, the control hub, and
the video view (size, FF part, ground plane) kept in step with the alignment model."""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections import Counter
from collections.abc import Callable
from dataclasses import replace
from typing import Any

from ..settings import Settings
from .drivers import Driver, SimDriver
from .ground import GroundError, GroundPlane, GroundPoints, anchored, demo_ground, refitted
from .hub import ControlHub
from .rosbridge import RosbridgeDriver
from .view import VideoView

log = logging.getLogger(__name__)

VIEW_POLL_S = 0.5
#: A model whose view or ground plane could not be made is tried again after this long.
RETRY_S = 5.0


def make_driver(settings: Settings) -> Driver:
    if settings.driver == "rosbridge":
        return RosbridgeDriver(settings.rosbridge_url, settings.rosbridge_topic)
    return SimDriver()


class Teleop:
    """``model_info()`` gives the alignment model in use (``{"id", "path"}`` or None);
    ``demo_rig`` names the demo rig when the cameras are the demo (its ground plane follows
    from the virtual rig)."""

    def __init__(
        self,
        settings: Settings,
        model_info: Callable[[], dict[str, Any] | None],
        demo_rig: str | None,
    ) -> None:
        self.settings = settings
        self.driver = make_driver(settings)
        self.hub = ControlHub(settings, self.driver)
        self.model_info = model_info
        self.demo_rig = demo_rig
        self.ground_error: str | None = None
        self.sockets: Counter[str] = Counter()  # open control sockets per client address
        self._model: Any = None
        self._task: asyncio.Task | None = None
        # The view must be loaded again: its ground plane could not be made, or one was set
        # while a new model's view was being loaded.
        self._reload = False

    async def start(self) -> None:
        await self.hub.start()
        self._task = asyncio.get_running_loop().create_task(self._follow_model())

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        await self.hub.stop()

    async def _follow_model(self) -> None:
        while True:
            info = self.model_info()
            view = self.hub.view
            # Compared with the view in use, not with the last model loaded: whatever put
            # another model's view there, the next poll puts this model's back.
            if info is not None and (
                self._reload or view is None or view.model_id != str(info.get("id"))
            ):
                self._reload = False
                try:
                    await asyncio.to_thread(self._load_view, info)
                except Exception as exc:  # the stream goes on; tap-to-go says why it cannot
                    self._reload = True
                    self.ground_error = f"no ground plane for model {info.get('id')}: {exc}"
                    view = self.hub.view
                    if view is not None and view.model_id != str(info.get("id")):
                        self.hub.view = None  # the old geometry is not the video's any more
                    log.warning("control: %s; retrying in %.0f s", self.ground_error, RETRY_S)
                    await asyncio.sleep(RETRY_S)
            await asyncio.sleep(VIEW_POLL_S)

    def _load_view(self, info: dict[str, Any]) -> None:
        import stitching

        model_id = str(info["id"])
        model = stitching.AlignmentModel.load(info["path"])
        view = VideoView.from_model(model, self.settings.output_max, None, model_id)
        # The new geometry without a ground plane until one is made for it: a tap must never
        # map through a homography made for another canvas.
        self.hub.view = view
        self._model = model
        self.hub.view = replace(view, ground=self._ground_for(model, view))

    def _ground_for(self, model: Any, view: VideoView) -> GroundPlane | None:
        self.ground_error = None
        try:
            saved = GroundPlane.load(self.settings.state_dir)
        except GroundError as exc:
            self.ground_error = str(exc)
            saved = None
        if saved is not None and saved.anchors and saved.model_id != view.model_id:
            # A realignment moved the canvas: the same camera pixels, the same floor points.
            moved = refitted(saved, model, view.size, view.model_id or "")
            if moved is None:
                raise GroundError("its points left the video: set it again (PUT /api/ground)")
            moved.save(self.settings.state_dir)
            log.info("control: ground plane carried over to model %s", view.model_id)
            saved = moved
        if saved is not None:
            return saved
        if self.demo_rig is not None:
            return demo_ground(self.demo_rig, model, view.size, view.ff_bottom)
        return None

    def set_ground(self, plane: GroundPlane, request: GroundPoints) -> GroundPlane:
        """A ground plane set by the owner: tied to camera pixels (so that it survives a
        realignment), saved, and used from now on."""
        view = self.hub.view
        if view is not None and self._model is not None:
            plane = anchored(plane, *request.arrays(), self._model, view.model_id or "")
        plane.save(self.settings.state_dir)
        self.ground_error = None
        if view is not None and self.hub.view is view:
            self.hub.view = replace(view, ground=plane)
        elif view is not None:  # a new model's view came meanwhile: it takes the plane anew
            self._reload = True
        return plane

    @property
    def video_size(self) -> tuple[int, int] | None:
        return None if self.hub.view is None else self.hub.view.size
