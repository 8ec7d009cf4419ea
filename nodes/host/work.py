"""The host's texture work: one (shot, camera) job per texture worker in turn, reassigned when a
worker's liveliness goes, adopted from disk when a worker's message was lost; and the depth the
renderer sends back (``store_depth``).

Publishes ``work/texture/<worker>``; takes ``shot/*/texture/*`` and ``shot/*/depth/*``. Every
method but ``on_texture`` runs with the host's lock held.
"""

from __future__ import annotations

from nodes.host.shots import ShotState
from protocol.messages import Depth, TextureJob, TextureMsg


class TextureWork:
    def __init__(self, host):
        self.host = host
        self.workers: list[str] = []
        self.cycle = 0

    @property
    def node(self):
        return self.host.node

    def joined(self, worker: str) -> None:
        if worker not in self.workers:
            self.workers.append(worker)
            self.node.log.info("texture worker %s joined", worker)
            self.assign_pending()

    def left(self, worker: str) -> None:
        if worker in self.workers:
            self.workers.remove(worker)
            self.node.log.warning("texture worker %s left: reassigning its jobs", worker)
            self.reassign_from(worker)

    def adopt_stored(self, s: ShotState) -> None:
        """Count as done the cameras whose textures are complete on disk but unrecorded: a worker
        wrote them while this host was down or not yet subscribed, and its message was lost."""
        on_disk = {c for c in s.delivered if c not in s.textures_done and s.folder.has_textures(c)}
        if on_disk:
            s.textures_done |= on_disk
            for c in on_disk:
                s.jobs.pop(c, None)
            self.host.recorder.changed(s)

    def assign_shot(self, s: ShotState) -> None:
        """Hand out every delivered camera of a ready shot that is neither done nor out."""
        self.adopt_stored(s)
        for cam in sorted(s.delivered):
            if cam not in s.jobs and cam not in s.textures_done and not s.folder.has_textures(cam):
                self._assign(s, cam, attempt=1)

    def assign_pending(self) -> None:
        for s in self.host.shots.values():
            if s.ready:
                self.assign_shot(s)

    def reassign_from(self, worker: str) -> None:
        for s in self.host.shots.values():
            for cam, w in list(s.jobs.items()):
                if w == worker and cam not in s.textures_done:
                    if s.folder.has_textures(cam):
                        s.textures_done.add(cam)
                        continue
                    self.node.counters["reassigned_jobs"] += 1
                    self._assign(s, cam, attempt=2)

    def _assign(self, s: ShotState, cam: str, attempt: int) -> None:
        if not self.workers:
            s.jobs.pop(cam, None)
            return  # assigned when a worker joins
        worker = self.workers[self.cycle % len(self.workers)]
        self.cycle += 1
        s.jobs[cam] = worker
        self.node.publish(self.node.keys.texture_work(worker), TextureJob(s.shot, cam, worker, str(s.dir), attempt))

    def on_texture(self, msg: TextureMsg, key: str) -> None:
        """A camera's textures: stored (a remote worker sent them; a local one wrote them already)
        outside the host's lock, then recorded."""
        host = self.host
        with host.lock:
            s = host.known_shot(msg.shot)
            if s is None:
                self.node.log.warning("texture for unknown shot %s dropped", msg.shot)
                return
            if msg.cam in s.textures_done:
                self.node.counters["duplicate_textures"] += 1
                return
        paths = s.folder.texture_paths(msg.cam)
        if not all(p.exists() for p in paths.values()):
            s.folder.write_textures(msg.cam, {"fg": msg.fg_png, "bg": msg.bg_jpg, "mask": msg.mask_png})
        with host.lock:
            s.textures_done.add(msg.cam)
            s.texture_seconds[msg.cam] = {k: float(v) for k, v in msg.seconds.items() if isinstance(v, (int, float))}
            s.jobs.pop(msg.cam, None)
            host.recorder.changed(s)


def store_depth(host, msg: Depth, key: str) -> None:
    """A camera's depth from the renderer (``shot/<s>/depth/<cam>``): written to the shot's
    ``depth/`` when absent (a renderer on this machine wrote it already), outside the host's lock.

    A message whose shot or camera is not its key's is counted in ``bad_messages`` and dropped.
    """
    node = host.node
    parts = node.keys.parse(key)
    if parts[1::2] != [msg.shot, msg.cam]:
        node.counters["bad_messages"] += 1
        node.log.warning("depth of shot %s camera %s on the key %s dropped: not its key", msg.shot, msg.cam, key)
        return
    with host.lock:
        s = host.known_shot(msg.shot)
    if s is None:
        node.log.warning("depth for unknown shot %s (camera %s) dropped", msg.shot, msg.cam)
        return
    if s.folder.depth_json(msg.cam).is_file():  # the JSON is written last: the images are there too
        node.counters["duplicate_depth"] += 1
        return
    s.folder.write_depth(msg.cam, msg.depth_png, msg.conf_png, msg.meta)
    node.counters["stored_depth"] += 1
    node.log.info("shot %s: depth of %s stored (from %s)", msg.shot, msg.cam, msg.node)
