"""A run in the browser: viser serves the scene, and each client's camera is rendered by
the run's own renderer (Run.render_image, the path make eval and make render use).

A browser opens at the first training camera with the overlays (cameras, box, grid) off
until asked. One thread renders for every client in turn, newest camera first: a frame at
a low resolution (sized from the pace measured at start) while the camera moves, refined at full resolution once it has stood still
for SETTLE_SECONDS; a refined frame whose camera moved while it rendered is dropped (a
preview is shown, and the newest camera rendered next: the camera keeps moving on
screen while it is dragged). The
thread sleeps while no client is connected, and beside a training loop it limits itself
to a share of the time (`max_share`: it waits after each frame in proportion to the
frame's cost). Rendering only reads the fields' and the grid's variables.
"""

from __future__ import annotations

import dataclasses
import socket
import threading
import time
from typing import Callable, Dict, Optional

import numpy as np

from cheaper_nerf_tf.errors import UserError
from cheaper_nerf_tf.rendering.images import to_uint8
from cheaper_nerf_tf.viewer import cameras

MODES = ("rgb", "depth", "opacity")
SETTLE_SECONDS = 0.2
# a moving camera renders a preview sized from this machine's measured pace (at start) to
# take about PREVIEW_SECONDS, between PREVIEW_MIN pixels tall and the full height
PREVIEW_SECONDS = 0.15
PREVIEW_MIN = 32
THUMB_HEIGHT = 24  # the training cameras' images drawn in their frustums
GRID_EVERY_SECONDS = 10.0  # the occupied cells are redrawn this often while training


def check_port_free(host: str, port: int, flag: str) -> None:
    """A UserError naming the port and the flag that changes it, if port is taken."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host if host not in ("localhost", "") else "127.0.0.1", port))
        except OSError:
            raise UserError(f"port {port} on {host} is in use (another viewer or "
                            f"server?): choose a free one with {flag}") from None


@dataclasses.dataclass
class ClientState:
    """What was last sent to one client."""
    key: Optional[tuple] = None  # the camera and settings of the last frame sent
    moved_at: float = 0.0
    refined: bool = False
    mode: str = "rgb"
    status: object = None  # its GUI line
    frame: Optional[np.ndarray] = None  # the last frame sent, uint8 [H, W, 3]


class Viewer:
    """Serve `run` (a training.run.Run or Trainer) at http://host:port.

    Args:
      run: has render_image(c2w, camera), scene, and grid (an OccupancyGrid or None).
      full_height: the refined frame's height in pixels (default: the scene's, at most
        400). The preview's height (a moving camera) follows the pace measured at start.
      max_share: the largest fraction of wall time the render thread may spend
        rendering (1: no limit; 0.15 beside training).
      port_flag: how the user changes the port, for the error when it is taken.
    """

    def __init__(self, run, host: str = "localhost", port: int = 8080, *,
                 log: Callable[[str], None] = print, full_height: int = 0,
                 max_share: float = 1.0, port_flag: str = "--viewer_port"):
        self.run, self.host, self.port, self.log = run, host, int(port), log
        scene = run.scene
        self.full_height = int(full_height or min(scene.height, 400))
        self.preview_height = max(min(PREVIEW_MIN, self.full_height), 1)
        self.max_share = float(max_share)
        self.port_flag = port_flag
        self.clients: Dict[int, ClientState] = {}
        self.frames = 0  # frames sent, all clients
        self.render_seconds = 0.0
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: Optional[threading.Thread] = None
        self._grid_drawn = 0.0
        # off until asked: the first frame a person sees is the scene itself
        self.overlays = {"cameras": False, "box": False, "grid": False}
        self._handles: Dict[str, list] = {k: [] for k in self.overlays}
        self._boxes: Dict[int, dict] = {}  # client id -> {overlay: its checkbox}
        self.server = None

    # --- life cycle -----------------------------------------------------------------------
    def start(self) -> "Viewer":
        import viser

        check_port_free(self.host, self.port, self.port_flag)
        # trace the renderer here, in the caller's thread: the render thread then only
        # runs it (tracing sets the fields' precision policy, which a training loop uses)
        scene = self.run.scene
        fov, aspect = cameras.fov_y(scene.height, scene.focal), scene.width / scene.height
        self.run.render_image(scene.poses[0], cameras.view_camera(fov, 1.0, 1, scene))
        self.preview_height = self._preview_height(fov, aspect)
        self.server = viser.ViserServer(host=self.host, port=self.port, verbose=False)
        self._draw_scene()
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(self._disconnect)
        self._thread = threading.Thread(target=self._loop, name="viewer", daemon=True)
        self._thread.start()
        self.log(f"viewer on http://{self.host}:{self.port}: frames {self.full_height} px "
                 f"tall, {self.preview_height} while the camera moves (Ctrl-C stops it)")
        return self

    def _preview_height(self, fov: float, aspect: float) -> int:
        """The preview height whose frame takes about PREVIEW_SECONDS at the pace of one
        timed PREVIEW_MIN-pixel frame (rays/s; the tracing is done)."""
        pose = self.opening_pose()
        camera = cameras.view_camera(fov, aspect, PREVIEW_MIN, self.run.scene)
        t0 = time.perf_counter()
        self.run.render_image(pose, camera)
        pace = camera.height * camera.width / max(time.perf_counter() - t0, 1e-6)
        height = int(np.sqrt(pace * PREVIEW_SECONDS / aspect))
        return int(np.clip(height, min(PREVIEW_MIN, self.full_height), self.full_height))

    def opening_pose(self) -> np.ndarray:
        """[4, 4] where a browser opens: the first training camera, whose view the field
        has learned best."""
        scene = self.run.scene
        train = scene.splits.get("train", [])
        return scene.poses[train[0] if len(train) else 0]

    def stop(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
        if self.server is not None:
            self.server.stop()
            self.server = None

    def serve_forever(self) -> None:
        """Block until Ctrl-C, then stop."""
        try:
            while not self._stop.is_set():
                time.sleep(0.5)
        except KeyboardInterrupt:
            self.log("viewer stopped")
        finally:
            self.stop()

    # --- the scene's fixed parts ----------------------------------------------------------
    def _draw_scene(self) -> None:
        scene, s = self.run.scene, self.server.scene
        up = scene.poses[:, :3, 1].mean(0)
        s.set_up_direction(tuple(float(v) for v in up / max(np.linalg.norm(up), 1e-9)))
        train = scene.splits["train"]
        fov = cameras.fov_y(scene.height, scene.focal)
        radius = float(np.linalg.norm(scene.poses[:, :3, 3], axis=-1).mean())
        thumbs = scene.downscaled(max(scene.height // THUMB_HEIGHT, 1))
        for k, i in enumerate(train):
            wxyz, pos = cameras.viewer_from_c2w(scene.poses[i])
            self._handles["cameras"].append(s.add_camera_frustum(
                f"/cameras/{k}", fov=fov, aspect=scene.width / scene.height,
                scale=0.05 * max(radius, 1e-3), wxyz=wxyz, position=pos,
                image=to_uint8(thumbs.images[i]), format="jpeg",
                visible=self.overlays["cameras"]))
        if scene.ndc:  # the box and grid live in NDC space, not the cameras' world
            return
        box = getattr(self.run, "aabb", None)
        if box is not None:
            lo, hi = np.asarray(box, np.float32).reshape(2, 3)
            corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                                for z in (lo[2], hi[2])], np.float32)
            edges = [(a, b) for a in range(8) for b in range(a + 1, 8)
                     if bin(a ^ b).count("1") == 1]
            self._handles["box"].append(s.add_line_segments(
                "/box", points=corners[np.array(edges)], colors=(200, 120, 0),
                line_width=2.0, visible=self.overlays["box"]))
        self._draw_grid()

    def _draw_grid(self) -> None:
        grid = getattr(self.run, "grid", None)
        if grid is None or self.server is None:
            return
        occupied = np.nonzero(grid.occupied.numpy())[0]
        pts = grid.cell_points(occupied).numpy() if len(occupied) else np.zeros((0, 3))
        self._handles["grid"] = [self.server.scene.add_point_cloud(
            "/grid", points=pts.astype(np.float32), colors=(40, 160, 220),
            point_size=float(grid.cell_size.numpy().min()) * 0.15,
            visible=self.overlays["grid"])]
        self._grid_drawn = time.perf_counter()

    def show(self, overlay: str, visible: bool) -> None:
        """Show or hide an overlay ('cameras', 'box' or 'grid') for every client, and tick
        or clear its checkbox on every client's panel."""
        visible = bool(visible)
        if self.overlays[overlay] == visible:
            return  # already so (this also ends the echo of the checkboxes' callbacks)
        self.overlays[overlay] = visible
        for handle in self._handles[overlay]:
            handle.visible = visible
        with self._lock:
            boxes = [b[overlay] for b in self._boxes.values()]
        for box in boxes:
            box.value = visible

    # --- clients --------------------------------------------------------------------------
    def _connect(self, client) -> None:
        scene = self.run.scene
        state = ClientState()
        wxyz, pos = cameras.viewer_from_c2w(self.opening_pose())
        client.camera.fov = cameras.fov_y(scene.height, scene.focal)
        client.camera.wxyz, client.camera.position = wxyz, pos
        mode = client.gui.add_dropdown("show", MODES, initial_value="rgb")
        state.status = client.gui.add_markdown("waiting for the first frame")

        @mode.on_update
        def _(_event) -> None:
            state.mode = mode.value
            self._wake.set()

        boxes = {}
        for name in self.overlays:
            box = boxes[name] = client.gui.add_checkbox(name,
                                                        initial_value=self.overlays[name])
            box.on_update(lambda _e, name=name, box=box: self.show(name, box.value))

        @client.camera.on_update
        def _(_camera) -> None:
            self._wake.set()

        with self._lock:
            self.clients[client.client_id] = state
            self._boxes[client.client_id] = boxes
        self._wake.set()

    def _disconnect(self, client) -> None:
        with self._lock:
            self.clients.pop(client.client_id, None)
            self._boxes.pop(client.client_id, None)

    # --- rendering ------------------------------------------------------------------------
    def _loop(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(timeout=SETTLE_SECONDS)
            self._wake.clear()
            with self._lock:
                ids = list(self.clients)
            if not ids:
                continue
            if (getattr(self.run, "grid", None) is not None and
                    time.perf_counter() - self._grid_drawn > GRID_EVERY_SECONDS):
                self._safely(self._draw_grid)
            for cid in ids:
                if self._stop.is_set():
                    break
                self._safely(self._serve, cid)

    def _safely(self, fn, *args) -> None:
        """A client that disconnects mid-frame (or any failure sending to it) costs that
        frame, never the server or the training beside it."""
        try:
            fn(*args)
        except Exception as e:  # noqa: BLE001 (the thread must outlive any one client)
            self.log(f"viewer: a frame was dropped ({type(e).__name__}: {e})")

    def _serve(self, cid: int) -> None:
        clients = self.server.get_clients() if self.server else {}
        client, state = clients.get(cid), self.clients.get(cid)
        if client is None or state is None:
            return
        key = self._camera_key(client, state)
        now = time.perf_counter()
        if key != state.key:
            height = self.preview_height
            state.moved_at, state.refined = now, False
        elif not state.refined and now - state.moved_at >= SETTLE_SECONDS:
            height = self.full_height
        else:
            return  # nothing new, or not settled yet: the loop's timeout comes back
        frame, info = self.render_frame(key, height, state.mode)
        if self._camera_key(client, state) != key:
            self._wake.set()  # the camera moved while this frame rendered
            if height == self.full_height:
                return  # a stale refinement is dropped; a stale preview still shows motion
            key = None  # (and the next pass renders the newest camera)
        client.scene.set_background_image(frame, format="png")
        state.key, state.frame = key, frame
        state.refined = height == self.full_height
        state.status.content = info
        self.frames += 1

    @staticmethod
    def _camera_key(client, state: ClientState) -> tuple:
        cam = client.camera
        return (tuple(np.round(cam.wxyz, 6)), tuple(np.round(cam.position, 6)),
                round(float(cam.fov), 6), round(float(cam.aspect), 6), state.mode)

    def render_frame(self, key: tuple, height: int, mode: str):
        """The frame of a camera key at `height` pixels: (uint8 [H, W, 3], status line)."""
        wxyz, pos, fov, aspect, _ = key
        c2w = cameras.c2w_from_viewer(wxyz, pos)
        camera = cameras.view_camera(fov, aspect, height, self.run.scene)
        t0 = time.perf_counter()
        out = self.run.render_image(c2w, camera)
        seconds = time.perf_counter() - t0
        self.render_seconds += seconds
        if mode == "depth":
            img = np.repeat(self.run.depth_image(out["depth"])[..., None], 3, -1)
        elif mode == "opacity":
            img = np.repeat(out["acc"][..., None], 3, -1)
        else:
            img = out["rgb"]
        if self.max_share < 1.0:  # beside training: keep to a share of the time
            self._stop.wait(seconds * (1.0 / self.max_share - 1.0))
        info = (f"{mode} {camera.width}x{camera.height} in {seconds:.2f} s"
                f"{'' if height == self.full_height else ' (preview)'}")
        return to_uint8(img), info
