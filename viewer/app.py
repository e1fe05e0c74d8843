"""The viewer server: one viser server, one :class:`~viewer.session.Session` per browser, the
maps they open (read once, shared read-only), and the annotation sync between browsers.

The server is the store's writer while it runs (reviews, annotations); every write is its own
short transaction, so a CLI job can still write between them. Annotations changed here reach the
other browsers at once; changes from other processes are picked up by a poll of the store every
``poll_s`` seconds.
"""

from __future__ import annotations

import getpass
import logging
import socket
import threading
import time
from dataclasses import dataclass, field

import cv2
import numpy as np
import viser
from scipy.spatial import cKDTree

from backend.errors import MapreviewError
from backend.export import matte_mesh
from backend.lod import decimate, simplify_mesh
from backend.mapview import MapView, list_versions, load_map_view, map_run, map_runs
from backend.plyio import PlyMap
from backend.review import (
    Annotation,
    annotations_revision,
    latest_reviews,
    list_annotations,
)
from backend.workspace import Workspace
from perception.labels import Label
from reconstruction.fusion import MAP_LABELS
from viewer.access import Access, AuthProxy
from viewer.layers import label_mask, vertex_colors
from viewer.minimap import Plan, floor_plan
from viewer.session import Session

log = logging.getLogger(__name__)

#: Thumbnail width (pixels) on frustums and in the "frames that saw it" list.
THUMB_WIDTH = 128


@dataclass
class LoadedMap:
    """A version's map as the sessions share it: the view, the mesh browsers get, sizes for drawing."""

    workspace: Workspace
    view: MapView
    bounds: tuple[np.ndarray, np.ndarray]  #: (3,) min and max corner, metres
    point_size: float  #: metres
    frustum_scale: float  #: metres
    display: PlyMap | None  #: the mesh as browsers get it (vertex-clustered to the viewer's mesh budget)
    _thumbs: dict[int, np.ndarray] = field(default_factory=dict)
    _tree: cKDTree | None = None
    _cache: dict[tuple, object] = field(default_factory=dict)
    _memo_lock: threading.Lock = field(default_factory=threading.Lock)

    @classmethod
    def read(cls, workspace: Workspace, site: str, version: str, mesh_budget: int) -> LoadedMap:
        view = load_map_view(workspace, site, version)
        mesh = view.mesh
        centres = np.array([f.world_from_cam[:3, 3] for f in view.frames if f.world_from_cam is not None])
        pts = [a for a in (mesh.xyz if mesh is not None else None, centres if len(centres) else None,
                           view.sparse_xyz if len(view.sparse_xyz) else None) if a is not None and len(a)]
        if not pts:
            raise MapreviewError(f"{site}/{version} has nothing to show yet: run `mapreview process {site} {version}`")
        allp = np.vstack(pts)
        lo, hi = np.percentile(allp, 1, axis=0), np.percentile(allp, 99, axis=0)
        extent = float(np.linalg.norm(hi - lo))
        faces = mesh.faces if mesh is not None and mesh.faces is not None else np.zeros((0, 3), np.int32)
        display = None
        if len(faces):
            keep, small = simplify_mesh(mesh.xyz, faces, mesh_budget)
            display = PlyMap(mesh.xyz[keep], mesh.rgb[keep], mesh.normals[keep], mesh.labels[keep],
                             mesh.confidence[keep], small)
        # viser sizes a frustum by its volume: its image lies about 1.9 x scale ahead for a 60-degree
        # view; a third of the step between frames keeps neighbouring frustums apart.
        step = float(np.median(np.linalg.norm(np.diff(centres, axis=0), axis=1))) if len(centres) > 1 else extent / 100
        return cls(workspace, view, (lo, hi), point_size=1.5 * (view.voxel_m or extent / 500),
                   frustum_scale=float(np.clip(step / 3, 0.02, 0.5)), display=display)

    def near(self, point: np.ndarray) -> tuple[int, np.ndarray]:
        """The map vertex nearest a world point (metres), and the frames (sorted indices) that saw
        the surface around it: any map vertex within two voxels of the nearest one's distance. The
        display mesh is simplified, and a single vertex may have no frame whose depth agreed with it
        (one interpolated across a hole), so a click lists what saw its neighbourhood."""
        with self._memo_lock:
            if self._tree is None:
                self._tree = cKDTree(self.view.mesh.xyz)
        p = np.asarray(point, np.float64)
        d0, nearest = self._tree.query(p)
        rows = self._tree.query_ball_point(p, d0 + 2 * (self.view.voxel_m or 0.02))
        v = self.view
        frames = np.unique(np.concatenate([v.seen_frames[v.seen_ptr[i]:v.seen_ptr[i + 1]] for i in rows]))
        return int(nearest), frames.astype(np.int64)

    def thumbnail(self, idx: int) -> np.ndarray:
        """(h, THUMB_WIDTH, 3) uint8 RGB of a frame (grey when its image is unreadable)."""
        if idx not in self._thumbs:
            f = self.view.frame(idx)
            img = cv2.imread(str(f.image), cv2.IMREAD_REDUCED_COLOR_2)
            h = max(round(THUMB_WIDTH * f.height / max(f.width, 1)), 1)
            self._thumbs[idx] = (np.full((h, THUMB_WIDTH, 3), 128, np.uint8) if img is None else
                                 cv2.cvtColor(cv2.resize(img, (THUMB_WIDTH, h), interpolation=cv2.INTER_AREA),
                                              cv2.COLOR_BGR2RGB))
        return self._thumbs[idx]

    def _memo(self, key: tuple, make):
        """``make()`` once per key for all sessions (the last few answers are kept)."""
        with self._memo_lock:
            if key not in self._cache:
                if len(self._cache) >= 16:
                    self._cache.pop(next(iter(self._cache)))
                self._cache[key] = make()
            return self._cache[key]

    def shown(self, labels: frozenset[Label], cut_m: float, xyz: np.ndarray, vertex_labels: np.ndarray) -> np.ndarray:
        """(N,) bool: vertices with a label in ``labels`` and at most ``cut_m`` metres high."""
        return label_mask(vertex_labels, set(labels)) & (xyz[:, 2] <= cut_m)

    def cloud(self, labels: frozenset[Label], cut_m: float, budget: int) -> tuple[np.ndarray, int]:
        """The point cloud a browser gets: (P,) indices of the map's vertices shown (see
        :meth:`shown`), voxel-decimated to at most ``budget`` points, and how many were shown
        (decimating takes seconds on a big map)."""
        def make():
            mesh = self.view.mesh
            keep = np.flatnonzero(self.shown(labels, cut_m, mesh.xyz, mesh.labels))
            return keep[decimate(mesh.xyz[keep], budget)], len(keep)

        return self._memo(("cloud", labels, float(cut_m), int(budget)), make)

    def mesh_glb(self, labels: frozenset[Label], cut_m: float, mode: str) -> bytes | None:
        """The display mesh's shown part (see :meth:`shown`) as GLB bytes, coloured by ``mode``
        (:data:`~viewer.layers.COLOR_MODES`); None when no face is shown."""
        def make():
            disp = self.display
            sub = disp.subset(self.shown(labels, cut_m, disp.xyz, disp.labels))
            if not len(sub.faces):
                return None
            tm = matte_mesh(sub.xyz, sub.faces, sub.normals, vertex_colors(mode, sub.rgb, sub.labels, sub.confidence))
            return tm.export(file_type="glb")

        return None if self.display is None else self._memo(("mesh", labels, float(cut_m), mode), make)

    def plan(self, cut_m: float) -> Plan:
        """The floor plan of the map below ``cut_m`` (metres), with the camera path (minimap)."""
        def make():
            mesh = self.view.mesh
            path = np.array([f.world_from_cam[:3, 3] for f in self.view.frames if f.world_from_cam is not None])
            xyz = mesh.xyz if mesh is not None else np.zeros((0, 3), np.float32)
            labels = mesh.labels if mesh is not None else np.zeros(0, np.uint8)
            return floor_plan(xyz, labels, path.reshape(-1, 3), *self.bounds, cut_m=cut_m, metric=self.view.metric)
        return self._memo(("plan", round(cut_m, 2)), make)

    def reviews(self) -> dict[int, dict]:
        return latest_reviews(self.workspace, self.view.site, self.view.version)


class Viewer:
    """The viewer server on ``host:port``, opening ``site``/``version`` first; browsers get at most
    ``point_budget`` points of a cloud and ``mesh_budget`` vertices of a mesh. With an ``access``
    that requires tokens, viser listens on loopback and :class:`~viewer.access.AuthProxy` serves
    ``host:port`` (:mod:`viewer.access`)."""

    def __init__(self, workspace: Workspace, *, host: str = "127.0.0.1", port: int = 8080, site: str | None = None,
                 version: str | None = None, point_budget: int = 1_000_000, mesh_budget: int = 150_000,
                 author: str | None = None, poll_s: float = 1.0, cut_height: float = 2.2,
                 access: Access | None = None):
        self.workspace = workspace
        self.access = access or Access()
        versions = self.versions()
        if not versions:
            raise MapreviewError(f"{workspace.root}: no site with frames to show; run `mapreview demo`, or "
                                 "`mapreview ingest` and `mapreview process` a drive first")
        if site is not None and site not in versions:
            raise MapreviewError(f"no site {site!r} in {workspace.root} (sites: {', '.join(versions)})")
        site = site or next(iter(versions))
        if version is not None and version not in versions[site]:
            raise MapreviewError(f"no version {site}/{version} (versions: {', '.join(versions[site])})")
        self.initial = (site, version or versions[site][-1])
        self.point_budget = point_budget
        #: Most vertices of the mesh sent to a browser (about twice as many faces).
        self.mesh_budget = mesh_budget
        #: The default cut height (m): above it the ceiling hides the map seen from above.
        self.cut_height = cut_height
        #: The name a browser's name field starts with when its token does not name it (the
        #: server's user on an open loopback viewer; nobody behind a token).
        self.default_author = author or ("" if self.access.required else _user())
        self.poll_s = poll_s
        self._maps: dict[tuple[str, str], LoadedMap] = {}
        self._lock = threading.Lock()
        self.sessions: dict[int, Session] = {}
        self._revisions: dict[tuple[str, str], tuple] = {}
        #: What the store holds: site -> versions with frames, and (site, version) -> its map's run.
        self.catalog: tuple[dict[str, list[str]], dict[tuple[str, str], int]] = (versions, map_runs(workspace))
        #: Comparisons opened by some browser (:func:`viewer.compare.open_comparison`'s cache).
        self.comparisons: dict[tuple, object] = {}
        self.comparison_lock = threading.Lock()
        first = self.load(*self.initial)  # read before the first browser comes, not while it waits
        if first.view.mesh is not None and len(first.view.mesh.xyz):  # what a browser gets first
            first.cloud(frozenset(MAP_LABELS), self.cut_height, point_budget)
            first.mesh_glb(frozenset(MAP_LABELS), self.cut_height, "label")
        for f in first.view.frames:
            first.thumbnail(f.idx)
        if self.access.required:  # browsers reach viser only through the proxy (0: any free loopback port)
            self.server = viser.ViserServer(host="127.0.0.1", port=0, label="mapreview", verbose=False)
            self.proxy: AuthProxy | None = AuthProxy(self.access, host, port, self.server.get_port())
        else:
            self.server = viser.ViserServer(host=host, port=port, label="mapreview", verbose=False)
            self.proxy = None
        self.server.gui.configure_theme(control_width="large", dark_mode=False)
        self.server.on_client_connect(self._connect)
        self.server.on_client_disconnect(lambda c: self.sessions.pop(c.client_id, None))
        self._stop = threading.Event()
        self._poller = threading.Thread(target=self._poll, name="annotation-poll", daemon=True)
        self._poller.start()

    @property
    def url(self) -> str:
        """The address browsers open (a shared token included: it is what opens the viewer)."""
        host, port = (self.proxy.host, self.proxy.port) if self.proxy else (self.server.get_host(), self.server.get_port())
        if host in ("0.0.0.0", "::"):  # every interface: the name colleagues reach this machine by
            host = socket.gethostname()
        url = f"http://{'localhost' if host == '127.0.0.1' else host}:{port}"
        token = self.access.shared_token
        return f"{url}/?token={token}" if token else url

    def _connect(self, client: viser.ClientHandle) -> None:
        user = self.access.user_of(self.server, client)
        if user is None:  # reached viser's loopback port without the proxy: nothing for it
            log.warning("client %s did not come through the access proxy: no session", client.client_id)
            return
        self.sessions[client.client_id] = Session(self, client, user)

    def versions(self) -> dict[str, list[str]]:
        return list_versions(self.workspace)

    def load(self, site: str, version: str) -> LoadedMap:
        """The shared map of site/version, read again when it was fused again."""
        with self._lock:
            key = (site, version)
            cached = self._maps.get(key)
            if cached is None or cached.view.map_run != map_run(self.workspace, site, version):
                cached = self._maps[key] = LoadedMap.read(self.workspace, site, version, self.mesh_budget)
            return cached

    def annotations(self, site: str, version: str) -> list[Annotation]:
        return list_annotations(self.workspace, site, version)

    def annotations_changed(self, site: str, version: str) -> None:
        """Redraw the annotations in every browser showing site/version."""
        try:
            self._revisions[(site, version)] = annotations_revision(self.workspace, site, version)
        except MapreviewError:
            pass
        for s in list(self.sessions.values()):
            if s.loaded is not None and (s.loaded.view.site, s.loaded.view.version) == (site, version):
                try:
                    s.annotate.refresh()
                except Exception as exc:  # noqa: BLE001 -- one browser's failure (e.g. it just left) must not stop the others
                    log.warning("annotations not redrawn for client %s: %s", s.client.client_id, exc)

    def _poll(self) -> None:
        while not self._stop.wait(self.poll_s):
            self._poll_catalog()
            shown = {(s.loaded.view.site, s.loaded.view.version) for s in list(self.sessions.values()) if s.loaded}
            for key in shown:
                try:
                    rev = annotations_revision(self.workspace, *key)
                except MapreviewError as exc:  # the store is busy (a long write elsewhere) or gone: retry
                    log.warning("annotation poll: %s", exc)
                    continue
                if self._revisions.get(key, rev) != rev:
                    self.annotations_changed(*key)
                self._revisions[key] = rev

    def _poll_catalog(self) -> None:
        """Tell every browser when a version was added or a map made or fused again (by a
        ``process`` or ``compare`` running beside the viewer)."""
        try:
            now = (self.versions(), map_runs(self.workspace))
        except MapreviewError as exc:  # the store is busy (a long write elsewhere): next time
            log.warning("version poll: %s", exc)
            return
        before, self.catalog = self.catalog, now
        if now == before:
            return
        for s in list(self.sessions.values()):
            try:
                s.catalog_changed(before, now)
            except Exception as exc:  # noqa: BLE001 -- one browser's failure (e.g. it just left) must not stop the others
                log.warning("versions not updated for client %s: %s", s.client.client_id, exc)

    def stop(self) -> None:
        self._stop.set()
        if self.proxy is not None:
            self.proxy.stop()
        self.server.stop()


def serve(workspace: Workspace, *, host: str = "127.0.0.1", port: int = 8080, site: str | None = None,
          version: str | None = None, point_budget: int = 1_000_000, access: Access | None = None) -> None:
    """Serve the viewer until interrupted (Ctrl-C)."""
    viewer = Viewer(workspace, host=host, port=port, site=site, version=version, point_budget=point_budget,
                    access=access)
    print(f"mapreview viewer: {viewer.url}  (site {viewer.initial[0]}, version {viewer.initial[1]}; Ctrl-C stops)",
          flush=True)
    if viewer.access.required and viewer.access.shared_token is None:
        names = ", ".join(sorted(u.name for u in viewer.access.tokens.values()))
        print(f"users: {names}; each opens {viewer.url}/?token=THEIR_TOKEN", flush=True)
    elif viewer.access.required:
        print("Anyone with this address (its token) may open the viewer and sign with any name; "
              "--users FILE gives each user a token of their own.", flush=True)
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        viewer.stop()


def _user() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return "reviewer"
