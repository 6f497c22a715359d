"""The 3D view: a viser server beside the app, animating a simulated trajectory.

The mechanism is drawn from Pinocchio frame positions as line segments (each joint to
its parent joint, each frame to its joint), so any URDF + closure spec works; the human
finger is drawn in skin colour, the device in blue, the fingertip force as a red arrow
(``force_arrow_m_per_n`` metres per newton). Geometry is in metres, z up (dorsal), the
finger in the x–z plane. The server binds ``Settings.viewer_host`` (127.0.0.1), the share
button is off, and nothing is fetched from the network.
"""

from __future__ import annotations

import contextlib
import hmac
import secrets
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = [
    "LIVE_RATE_HZ",
    "VIEWER_TOKEN_PARAM",
    "LiveFeed",
    "Viewer",
    "ViewerScene",
    "mechanism_segments",
]

LIVE_RATE_HZ = 40.0
"""Frame rate of the 3D view while it follows a live device [Hz]."""

_FINGER_RGB = (230, 160, 120)
_DEVICE_RGB = (40, 90, 200)
_FORCE_RGB = (220, 30, 30)


def mechanism_segments(
    model: Any, q_frames: np.ndarray, human_joints: Sequence[str] = ()
) -> tuple[np.ndarray, np.ndarray]:
    """Line segments of a Pinocchio model at each configuration.

    Args:
        model: ``pinocchio.Model``.
        q_frames: configurations, shape (n, nq), rad.
        human_joints: joint names whose subtree is the patient's finger.

    Returns:
        ``(segments, colors)``: segment end points per configuration, m, shape
        (n, m, 2, 3), and per-point colours, uint8, shape (m, 2, 3).
    """
    import pinocchio as pin

    data = model.createData()
    names = list(model.names)
    human_ids = {names.index(j) for j in human_joints if j in names}

    def is_human(jid: int) -> bool:
        while jid > 0:
            if jid in human_ids:
                return True
            jid = model.parents[jid]
        return False

    pairs: list[tuple[str, int, int]] = []  # (kind, a, b): joint-joint or frame-joint
    colors: list[tuple[int, int, int]] = []
    for jid in range(1, model.njoints):
        pairs.append(("jj", model.parents[jid], jid))
        colors.append(_FINGER_RGB if is_human(jid) else _DEVICE_RGB)
    for fid, frame in enumerate(model.frames):
        if (
            frame.type in (pin.FrameType.OP_FRAME, pin.FrameType.FIXED_JOINT)
            and frame.parentJoint > 0
        ):
            pairs.append(("fj", fid, frame.parentJoint))
            colors.append(_FINGER_RGB if is_human(frame.parentJoint) else _DEVICE_RGB)
    segs = np.zeros((len(q_frames), len(pairs), 2, 3))
    for k, q in enumerate(q_frames):
        pin.forwardKinematics(model, data, np.asarray(q, dtype=float))
        pin.updateFramePlacements(model, data)
        for i, (kind, a, b) in enumerate(pairs):
            pa = data.oMi[a].translation if kind == "jj" else data.oMf[a].translation
            segs[k, i, 0] = pa
            segs[k, i, 1] = data.oMi[b].translation
    col = np.repeat(np.asarray(colors, dtype=np.uint8)[:, None, :], 2, axis=1)
    return segs, col


#: Query parameter carrying the viewer secret on the first page load.
VIEWER_TOKEN_PARAM = "exotwin_viewer"
_COOKIE = "exotwin_viewer"
_GATE_LOCK = threading.Lock()
_PENDING: dict[str, str] = {}


def _cookie_token(request: Any) -> str:
    for part in request.headers.get("Cookie", "").split(";"):
        name, _, value = part.strip().partition("=")
        if name == _COOKIE:
            return value
    return ""


def _query_token(path: str) -> str:
    from urllib.parse import parse_qs, urlsplit

    return (parse_qs(urlsplit(path).query).get(VIEWER_TOKEN_PARAM) or [""])[0]


def _gate(inner: Any, secret: str, host: str, port: int) -> Any:
    """Wrap viser's HTTP handler: every request needs the server's secret (``?exotwin_viewer=``
    on the first load, then an ``HttpOnly; SameSite=Strict`` cookie), and a websocket also
    needs ``Origin`` to be the viewer itself — a page on another origin, or a local process
    without the secret, gets 403 and nothing of the scene."""

    def ok(token: str) -> bool:
        return bool(token) and hmac.compare_digest(token.encode(), secret.encode())

    def process_request(connection: Any, request: Any) -> Any:
        from_query = ok(_query_token(request.path))
        allowed = from_query or ok(_cookie_token(request))
        if request.headers.get("Upgrade", "").lower() == "websocket":
            origin = request.headers.get("Origin", "")
            port_now = connection.local_address[1] if connection.local_address else port
            origins = {f"http://{h}:{port_now}" for h in (host, "127.0.0.1", "localhost")}
            if not allowed or origin not in origins:
                return connection.respond(403, "the 3D view needs the planning page's sign-in\n")
            return None
        if not allowed:
            return connection.respond(403, "open the 3D view from the signed-in planning page\n")
        response = inner(connection, request) if inner is not None else None
        if response is not None and from_query:
            response.headers["Set-Cookie"] = (
                f"{_COOKIE}={secret}; HttpOnly; SameSite=Strict; Path=/"
            )
        return response

    return process_request


def _install_gate() -> None:
    """Make viser's websockets server use :func:`_gate` (once per process)."""
    import websockets.asyncio.server as ws_server

    if getattr(ws_server.serve, "_exotwin_gate", False):
        return
    original = ws_server.serve

    def serve(handler: Any, host: Any = None, port: Any = None, **kwargs: Any) -> Any:
        secret = _PENDING.get("secret")
        if secret is not None:
            kwargs["process_request"] = _gate(
                kwargs.get("process_request"), secret, str(host), int(port or 0)
            )
        return original(handler, host, port, **kwargs)

    serve._exotwin_gate = True  # type: ignore[attr-defined]
    ws_server.serve = serve  # type: ignore[assignment, misc]  # patching websockets' class


@dataclass
class ViewerScene:
    """What the viewer animates.

    Attributes:
        label: caption (patient / plan).
        time_s: sample times, s, shape (n,).
        segments: mechanism line segments per sample, m, shape (n, m, 2, 3).
        colors: segment colours, uint8, shape (m, 2, 3).
        fingertip_m: fingertip position per sample, m, shape (n, 3).
        fingertip_force_n: fingertip force per sample, N, shape (n, 3).
    """

    label: str
    time_s: np.ndarray
    segments: np.ndarray
    colors: np.ndarray
    fingertip_m: np.ndarray
    fingertip_force_n: np.ndarray


@dataclass
class LiveFeed:
    """A live device for the viewer to follow (see :meth:`Viewer.show_live`).

    Attributes:
        label: caption (patient / source).
        model: ``pinocchio.Model`` of the mirrored mechanism (only read: the viewer keeps
            its own ``Data``).
        human_joints: joint names whose subtree is the patient's finger.
        fingertip_frame: contact frame name (``None``: no force arrow).
        latest: returns ``(stamp [s], q, fingertip force [N] in world axes)`` of the newest
            mirrored state, or ``None`` before the first one; called at the view's frame rate.
    """

    label: str
    model: Any
    human_joints: tuple[str, ...]
    fingertip_frame: str | None
    latest: Callable[[], tuple[float, np.ndarray, np.ndarray] | None]


class Viewer:
    """A viser server with one animated mechanism.

    Args:
        host: bind address (keep 127.0.0.1).
        port: first port tried; viser moves to the next free one.
        force_arrow_m_per_n: arrow length per newton of fingertip force, m/N.
    """

    def __init__(
        self, host: str = "127.0.0.1", port: int = 8081, force_arrow_m_per_n: float = 0.004
    ):
        self.host = host
        self.requested_port = port
        self.force_arrow_m_per_n = force_arrow_m_per_n
        self._server: Any = None
        self._scene: ViewerScene | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._new_scene = threading.Event()
        self._thread: threading.Thread | None = None
        self._handles: dict[str, Any] = {}
        self.scene_version = 0
        self._live: LiveFeed | None = None
        self.live_frames = 0
        """Frames drawn from the live device since the last :meth:`show_live`."""
        self.secret = ""
        """Per-start secret of the 3D view (in :attr:`access_url`, for signed-in users)."""

    # -- lifecycle ------------------------------------------------------------------------
    def start(self) -> None:
        """Start the viser server (behind :func:`_gate`) and the animation thread."""
        import viser

        self.secret = secrets.token_urlsafe(24)
        with _GATE_LOCK:
            _install_gate()
            _PENDING["secret"] = self.secret
            try:
                server = viser.ViserServer(host=self.host, port=self.requested_port, verbose=False)
            finally:
                _PENDING.pop("secret", None)
        server.gui.configure_theme(show_share_button=False, show_logo=False, dark_mode=False)
        server.scene.set_up_direction("+z")
        server.initial_camera.position = (0.035, -0.2, 0.02)
        server.initial_camera.look_at = (0.03, 0.0, 0.0)
        server.initial_camera.up = (0.0, 0.0, 1.0)
        server.scene.add_grid(
            "/grid", width=0.3, height=0.3, cell_size=0.01, plane="xz", position=(0.03, 0.01, 0.0)
        )
        self._label = server.gui.add_markdown("**exotwin** — run a simulation to see it here")
        self._playing = server.gui.add_checkbox("Play", initial_value=True)
        self._time = server.gui.add_slider(
            "Time (s)", min=0.0, max=1.0, step=0.01, initial_value=0.0
        )
        self._server = server
        self._stop.clear()
        self._thread = threading.Thread(target=self._animate, name="exotwin-viewer", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        """Stop animation and the server."""
        self._stop.set()
        self._new_scene.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)
            self._thread = None
        if self._server is not None:
            with contextlib.suppress(Exception):
                self._server.stop()
            self._server = None

    @property
    def running(self) -> bool:
        """Whether the viser server is up."""
        return self._server is not None

    @property
    def port(self) -> int | None:
        """Actual port of the viser server (``None`` when stopped)."""
        return int(self._server.get_port()) if self._server is not None else None

    @property
    def access_url(self) -> str | None:
        """The viewer page with this server's secret (handed only to signed-in users)."""
        return f"{self.url}/?{VIEWER_TOKEN_PARAM}={self.secret}" if self.url else None

    @property
    def url(self) -> str | None:
        """URL of the viewer page (``None`` when stopped)."""
        return f"http://{self.host}:{self.port}" if self._server is not None else None

    def client_count(self) -> int:
        """Browsers currently connected to the viewer."""
        return len(self._server.get_clients()) if self._server is not None else 0

    # -- content --------------------------------------------------------------------------
    def show(self, scene: ViewerScene) -> None:
        """Replace the animated scene (thread-safe)."""
        with self._lock:
            self._scene = scene
            self.scene_version += 1
        self._new_scene.set()

    def show_live(self, feed: LiveFeed) -> None:
        """Follow a live device (thread-safe): the closed chain and the fingertip-force
        arrow are redrawn from ``feed.latest()`` at :data:`LIVE_RATE_HZ` while a browser
        watches; :meth:`clear_live` returns to the last simulated scene."""
        with self._lock:
            self._live = feed
            self.live_frames = 0
            self.scene_version += 1
        self._new_scene.set()

    def clear_live(self) -> None:
        """Stop following the live device (thread-safe)."""
        with self._lock:
            if self._live is None:
                return
            self._live = None
            self.scene_version += 1
        self._new_scene.set()

    @property
    def live(self) -> bool:
        """Whether the view follows a live device."""
        return self._live is not None

    def _live_loop(self, feed: LiveFeed) -> None:
        """Draw ``feed`` until it is cleared or replaced (runs in the animation thread)."""
        import pinocchio as pin

        model = feed.model
        data = model.createData()
        tip_id = model.getFrameId(feed.fingertip_frame) if feed.fingertip_frame else None
        period = 1.0 / LIVE_RATE_HZ
        installed = False
        last_stamp: float | None = None
        deadline = time.monotonic()
        while not self._stop.is_set() and self._live is feed:
            deadline += period
            entry = feed.latest() if self.client_count() > 0 else None
            if entry is not None and entry[0] != last_stamp:
                stamp, q, force = entry
                q = np.asarray(q, dtype=float)
                segs, colors = mechanism_segments(model, q[None], feed.human_joints)
                pin.framesForwardKinematics(model, data, q)
                tip = (
                    np.asarray(data.oMf[tip_id].translation, dtype=float)
                    if tip_id is not None
                    else np.zeros(3)
                )
                force = np.asarray(force, dtype=float).reshape(3)
                try:
                    if not installed:
                        # viser's value setter is not next to its getter: mypy misses it
                        self._time.value = 0.0  # type: ignore[misc]  # inside the 1-frame range below
                        self._install(
                            ViewerScene(
                                label=f"{feed.label} (live)",
                                time_s=np.zeros(1),
                                segments=segs,
                                colors=colors,
                                fingertip_m=tip[None],
                                fingertip_force_n=force[None],
                            )
                        )
                        installed = True
                    else:
                        self._handles["mech"].points = segs[0].astype(np.float32)
                        self._handles["tip"].position = tuple(tip)
                        scene = ViewerScene("", np.zeros(1), segs, colors, tip[None], force[None])
                        self._handles["force"].points = self._arrow(scene, 0)
                    self.live_frames += 1
                    last_stamp = stamp
                except Exception:  # pragma: no cover - viewer is best effort
                    pass
            delay = deadline - time.monotonic()
            if delay < -period:  # fell behind: skip the missed frames
                deadline = time.monotonic()
            if self._new_scene.wait(max(delay, 0.0)):
                self._new_scene.clear()  # a simulated scene shown meanwhile waits for the end
                if self._live is not feed:
                    return

    def _install(self, scene: ViewerScene) -> None:
        server = self._server
        for handle in self._handles.values():
            with contextlib.suppress(Exception):
                handle.remove()
        self._handles = {
            "mech": server.scene.add_line_segments(
                "/mechanism", scene.segments[0], scene.colors, thickness=0.0025
            ),
            "tip": server.scene.add_icosphere(
                "/fingertip", radius=0.003, color=_FORCE_RGB, position=tuple(scene.fingertip_m[0])
            ),
            "force": server.scene.add_arrows(
                "/fingertip_force",
                self._arrow(scene, 0),
                _FORCE_RGB,
                shaft_radius=0.0012,
                head_radius=0.003,
                head_length=0.006,
            ),
        }
        scale_mm_per_n = self.force_arrow_m_per_n * 1000.0
        self._label.content = (
            f"**{scene.label}** — red arrow: fingertip force ({scale_mm_per_n:.0f} mm/N)"
        )
        self._time.max = float(max(scene.time_s[-1], 0.01))

    def _arrow(self, scene: ViewerScene, k: int) -> np.ndarray:
        start = scene.fingertip_m[k]
        end = start + scene.fingertip_force_n[k] * self.force_arrow_m_per_n
        if np.linalg.norm(end - start) < 1e-5:
            end = start + np.array([0.0, 0.0, 1e-5])
        return np.array([[start, end]], dtype=np.float32)

    def _animate(self) -> None:
        scene: ViewerScene | None = None
        k = 0
        period = 1.0 / 30.0
        t0 = time.monotonic()
        while not self._stop.is_set():
            live = self._live
            if live is not None and self._server is not None:
                self._new_scene.clear()
                self._live_loop(live)
                scene = None  # reinstall the simulated scene after live mode
                if self._scene is None:
                    for handle in self._handles.values():
                        with contextlib.suppress(Exception):
                            handle.remove()
                    self._handles = {}
                self._new_scene.set()
                continue
            if self._new_scene.is_set():
                self._new_scene.clear()
                with self._lock:
                    scene = self._scene
                if scene is not None and self._server is not None:
                    try:
                        self._install(scene)
                    except Exception:  # pragma: no cover - viewer is best effort
                        scene = None
                    k = 0
                    t0 = time.monotonic()
            if scene is None or len(scene.time_s) < 2 or self.client_count() == 0:
                self._new_scene.wait(0.2)  # nothing to animate, or nobody watching
                continue
            if self._playing.value:
                elapsed = (time.monotonic() - t0) % (float(scene.time_s[-1]) + 0.5)
                k = min(int(np.searchsorted(scene.time_s, elapsed)), len(scene.time_s) - 1)
                self._time.value = float(scene.time_s[k])  # type: ignore[misc]  # (setter)
            else:
                k = min(int(np.searchsorted(scene.time_s, self._time.value)), len(scene.time_s) - 1)
                t0 = time.monotonic() - float(scene.time_s[k])
            try:
                self._handles["mech"].points = scene.segments[k].astype(np.float32)
                self._handles["tip"].position = tuple(scene.fingertip_m[k])
                self._handles["force"].points = self._arrow(scene, k)
            except Exception:  # pragma: no cover - a handle removed mid-update
                pass
            time.sleep(period)
