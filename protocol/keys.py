"""Key expressions of the rig, all under ``ff/<rig>/`` (DESIGN.md wire contract)."""

from __future__ import annotations

from dataclasses import dataclass

from protocol.ids import check_id

ROLES = ("host", "camera", "geometry", "texture", "renderer", "web", "tool")


@dataclass(frozen=True)
class Keys:
    """Key expressions of one rig."""

    rig: str

    def __post_init__(self) -> None:
        check_id(self.rig, "rig id")

    @property
    def root(self) -> str:
        return f"ff/{self.rig}"

    # clock and commands
    @property
    def clock(self) -> str:
        return f"{self.root}/clock"

    @property
    def shoot_request(self) -> str:
        return f"{self.root}/cmd/shoot-request"

    @property
    def shoot(self) -> str:
        return f"{self.root}/cmd/shoot"

    @property
    def preview_request(self) -> str:
        """Operator -> cameras: send thumbnails while the lease lasts (the console is open)."""
        return f"{self.root}/cmd/preview-request"

    @property
    def camera_settings(self) -> str:
        """Operator -> cameras: lock (or unlock, or report) exposure and white balance."""
        return f"{self.root}/cmd/camera-settings"

    @property
    def render_request(self) -> str:
        """Operator -> renderer: render a stored shot again with other path options."""
        return f"{self.root}/cmd/render-request"

    def settings(self, cam: str) -> str:
        """Camera -> operator: what it applied of a ``cmd/camera-settings``."""
        return f"{self.root}/settings/{check_id(cam, 'camera id')}"

    @property
    def settings_all(self) -> str:
        return f"{self.root}/settings/*"

    def sync(self, cam: str) -> str:
        return f"{self.root}/sync/{check_id(cam, 'camera id')}"

    @property
    def sync_all(self) -> str:
        return f"{self.root}/sync/*"

    # presence
    def alive(self, role: str, node: str) -> str:
        if role not in ROLES:
            raise ValueError(f"unknown role {role!r}; one of {ROLES}")
        return f"{self.root}/alive/{role}/{check_id(node, 'node id')}"

    def alive_all(self, role: str = "*") -> str:
        return f"{self.root}/alive/{role}/*"

    # per shot
    def frame(self, shot: str, cam: str) -> str:
        return f"{self.root}/shot/{check_id(shot, 'shot id')}/frame/{check_id(cam, 'camera id')}"

    @property
    def frame_all(self) -> str:
        return f"{self.root}/shot/*/frame/*"

    def ack(self, shot: str, cam: str) -> str:
        return f"{self.root}/shot/{check_id(shot, 'shot id')}/ack/{check_id(cam, 'camera id')}"

    def ack_all_for(self, cam: str) -> str:
        return f"{self.root}/shot/*/ack/{check_id(cam, 'camera id')}"

    def clip(self, shot: str, cam: str) -> str:
        """Camera -> host: one chunk of the camera's clip (``ClipChunk``, --capture clip)."""
        return f"{self.root}/shot/{check_id(shot, 'shot id')}/clip/{check_id(cam, 'camera id')}"

    @property
    def clip_all(self) -> str:
        return f"{self.root}/shot/*/clip/*"

    def clip_ack(self, shot: str, cam: str) -> str:
        """Host -> camera: a chunk of its clip held (``ClipAck``)."""
        return f"{self.root}/shot/{check_id(shot, 'shot id')}/clip-ack/{check_id(cam, 'camera id')}"

    def clip_ack_all_for(self, cam: str) -> str:
        return f"{self.root}/shot/*/clip-ack/{check_id(cam, 'camera id')}"

    def ready(self, shot: str) -> str:
        return f"{self.root}/shot/{check_id(shot, 'shot id')}/ready"

    @property
    def ready_all(self) -> str:
        return f"{self.root}/shot/*/ready"

    def geometry(self, shot: str) -> str:
        return f"{self.root}/shot/{check_id(shot, 'shot id')}/geometry"

    @property
    def geometry_all(self) -> str:
        return f"{self.root}/shot/*/geometry"

    def texture(self, shot: str, cam: str) -> str:
        return f"{self.root}/shot/{check_id(shot, 'shot id')}/texture/{check_id(cam, 'camera id')}"

    @property
    def texture_all(self) -> str:
        return f"{self.root}/shot/*/texture/*"

    def depth(self, shot: str, cam: str) -> str:
        """Renderer -> host: one camera's subject depth and confidence (``Depth``, docs/depth.md)."""
        return f"{self.root}/shot/{check_id(shot, 'shot id')}/depth/{check_id(cam, 'camera id')}"

    @property
    def depth_all(self) -> str:
        return f"{self.root}/shot/*/depth/*"

    def result(self, shot: str) -> str:
        return f"{self.root}/shot/{check_id(shot, 'shot id')}/result"

    @property
    def result_all(self) -> str:
        return f"{self.root}/shot/*/result"

    def status(self, shot: str) -> str:
        return f"{self.root}/shot/{check_id(shot, 'shot id')}/status"

    @property
    def status_all(self) -> str:
        return f"{self.root}/shot/*/status"

    # work distribution and store
    def texture_work(self, worker: str) -> str:
        return f"{self.root}/work/texture/{check_id(worker, 'worker id')}"

    def store(self, shot: str, relpath: str) -> str:
        return f"{self.root}/store/{check_id(shot, 'shot id')}/{relpath}"

    @property
    def store_all(self) -> str:
        return f"{self.root}/store/**"

    @property
    def store_list(self) -> str:
        """(queryable) host -> anyone: the stored shots, newest first (``store/**`` refuses wildcards)."""
        return f"{self.root}/store-list"

    # previews for aiming (low-rate thumbnails)
    def preview(self, cam: str) -> str:
        return f"{self.root}/preview/{check_id(cam, 'camera id')}"

    @property
    def preview_all(self) -> str:
        return f"{self.root}/preview/*"

    def parse(self, key: str) -> list[str]:
        """The chunks of ``key`` after ``ff/<rig>/``; raises ValueError for a key of another rig."""
        prefix = self.root + "/"
        if not key.startswith(prefix):
            raise ValueError(f"key {key!r} is not under {prefix}")
        return key[len(prefix):].split("/")
