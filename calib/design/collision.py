"""Self-collision veto of a design (issue 9, item 5; docs/design.md, 5): a MuJoCo contact check.

``design.toml`` may name an MJCF scene of the robot::

    [collision]
    scene = "scene.xml"             # path relative to the design.toml's folder
    joints = ["joint1_joint", ...]  # optional; default joint{i}_joint (bench scenes), else joint{i}
    margin_m = 0.0                  # optional: a pair closer than this counts as a contact [m]
    ignore = [["link1_link", "link3_link"]]   # optional body pairs allowed to touch
    obstacles = ["device_link"]     # optional bodies outside the robot its bodies must not touch

A pose q (shape (h,), SI: rad or m, the robot file's joint values written to ``qpos``;
every other joint of the scene stays at ``qpos0``) *collides* when two geoms on bodies of
the robot come closer than ``margin_m`` (signed distance, negative = penetration).

Bodies of the robot: every body moved by one of the check's joints (the joint's body and
its subtree: links, tool, payload) plus the parent of each joint's body (the base link)
unless that is the world body. Geoms on other bodies (floor, device, fixtures) are
checked only when their body is named in ``obstacles`` (each against every robot body,
adjacency aside: a fixture hangs from the world body as the base does); otherwise this is
a *self*-collision veto.

Pairs that never count:

* bodies welded together (MuJoCo's ``body_weldid``: no joint between them) and adjacent
  bodies (one weld group the parent of the other), as MuJoCo's ``filterparent`` rule;
* body pairs excluded in the MJCF (``<contact><exclude body1 body2/>``);
* body pairs listed in ``ignore``;
* body pairs in contact at every one of :data:`AUTO_SAMPLES` random poses within the
  joint limits (fixed seed): overlaps built into the geometry, such as two capsules that
  both reach into an elbow or a wrist through a short or geometry-less link between them
  (the AR-607 bench scene's link2/link4 and link4/link6). No pose could avoid such a pair,
  so keeping it would veto every pose; :attr:`CollisionCheck.auto_ignored` lists them and
  :func:`calib.design.design` reports them among its warnings (as MoveIt's setup assistant
  disables "always in collision" pairs).

How: ``mujoco.mj_geomDistance`` on an explicit list of candidate geom pairs, after
``mj_kinematics``. Not ``mj_collision``: the bench scenes (and many others) give every geom
``contype = conaffinity = 0`` so that the physics has no contact forces, and ``mj_collision``
would find nothing. Setting the bits to 1 on a private copy of the model would work, but
then MuJoCo's own filters decide which pairs are tested (the ``filterparent`` flag, the
bit masks, world geoms such as the floor), contacts exist only within each geom's
``margin`` (so ``margin_m`` would have to be written into ``geom_margin`` and ``geom_gap``),
and the contact list would have to be filtered back to robot pairs. The explicit pair list
makes the check exactly what this docstring says, independent of the scene's contact
settings; the signed distance comes from the same narrow phase as ``mj_collision``
(meshes by their convex hulls). The cost is one call per pair per pose, about 1 us for
capsules: 3,000 AR-607 poses (8 geom pairs) take some 40 ms.

``mujoco`` is imported when a check is built, never by ``import calib``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from calib.design.errors import DesignError

AUTO_SAMPLES = 256  # random poses of the "always in contact" rule
AUTO_SEED = 0
_HINGE, _SLIDE = 3, 2  # mujoco.mjtJoint values of 1-dof joints
_KIND_TYPE = {"revolute": _HINGE, "prismatic": _SLIDE}


def _first_line(err: BaseException) -> str:
    text = str(err).strip()
    return text.splitlines()[0] if text else type(err).__name__


class CollisionCheck:
    """Self-collision check of robot poses on an MJCF scene (see the module docstring).

    Args:
        scene: MJCF file.
        limits: Joint limits, shape (h, 2) [rad or m]: the poses of the "always in contact"
            rule are drawn within them.
        joints: MJCF joint names of the robot's joints 1..h; default ``joint{i}_joint``
            (fkcal's bench scenes and simulated worlds) if the scene has all of them,
            else ``joint{i}`` (``fkcal export --format mjcf``).
        margin: A pair closer than this [m] is a contact (>= 0).
        ignore: Body-name pairs allowed to touch.
        kinds: The robot's joint kinds ("revolute"/"prismatic"), checked against the MJCF
            joint types when given.
        obstacles: Names of bodies outside the robot (a measuring device, a fixture) whose
            geoms the robot's must not touch.
        where: Prefix of error messages (the design.toml and table).

    Attributes:
        scene, joints, margin, ignore, obstacles: As given (joints resolved).
        pairs: Body-name pairs checked.
        auto_ignored: Body-name pairs in contact at every sampled pose, not checked.

    Raises:
        DesignError: missing or unloadable file, unknown joint or body, wrong joint type.
    """

    def __init__(
        self,
        scene: str | Path,
        limits: np.ndarray,
        joints: tuple[str, ...] | list[str] | None = None,
        margin: float = 0.0,
        ignore: tuple[tuple[str, str], ...] | list = (),
        kinds: tuple[str, ...] | None = None,
        where: str = "collision",
        obstacles: tuple[str, ...] = (),
    ):
        path = Path(scene)
        if not path.is_file():
            raise DesignError(f"{where}: scene {str(path)!r}: file not found")
        try:
            import mujoco
        except ImportError as err:  # pragma: no cover - mujoco is a dependency
            raise DesignError(f"{where}: the collision check needs the mujoco package ({err})") from None
        if not hasattr(mujoco, "mj_geomDistance"):  # pragma: no cover
            raise DesignError(f"{where}: the collision check needs mujoco >= 3.2 (mj_geomDistance)")
        try:
            model = mujoco.MjModel.from_xml_path(str(path))
        except Exception as err:  # mujoco raises ValueError with the parser's message
            raise DesignError(f"{where}: scene {str(path)!r} does not load as MJCF: {_first_line(err)}") from None
        if not np.isfinite(margin) or margin < 0:
            raise DesignError(f"{where}: margin_m: expected a finite number >= 0 [m], got {margin!r}")
        self._model = model
        self._data = mujoco.MjData(model)
        self.scene = path
        self.margin = float(margin)
        limits = np.asarray(limits, dtype=float)
        h = limits.shape[0]

        def name(obj, i: int) -> str:
            return mujoco.mj_id2name(model, obj, i) or f"#{i}"

        all_joints = [name(mujoco.mjtObj.mjOBJ_JOINT, i) for i in range(model.njnt)]
        if joints is None:
            for pattern in ("joint{}_joint", "joint{}"):
                cand = [pattern.format(i) for i in range(1, h + 1)]
                if all(c in all_joints for c in cand):
                    joints = cand
                    break
            else:
                raise DesignError(
                    f"{where}: joints: {path.name} has neither joint1_joint..joint{h}_joint nor joint1..joint{h}; "
                    f"give [collision] joints = [...] from its joints {all_joints}"
                )
        joints = tuple(joints)
        if len(joints) != h:
            raise DesignError(f"{where}: joints: expected {h} joint names (one per robot joint), got {len(joints)}")
        ids = []
        for k, jn in enumerate(joints):
            j = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, jn)
            if j < 0:
                raise DesignError(f"{where}: joints: {jn!r} is not a joint of {path.name}; its joints are {all_joints}")
            jt = int(model.jnt_type[j])
            if jt not in (_HINGE, _SLIDE):
                raise DesignError(f"{where}: joints: {jn!r} is not a hinge or slide joint")
            if kinds is not None and _KIND_TYPE[kinds[k]] != jt:
                raise DesignError(
                    f"{where}: joints: {jn!r} is a {'hinge' if jt == _HINGE else 'slide'} joint but robot joint "
                    f"{k + 1} is {kinds[k]}"
                )
            ids.append(j)
        self.joints = joints
        self._qadr = model.jnt_qposadr[np.array(ids, dtype=int)].copy()

        parent = model.body_parentid
        weld = model.body_weldid
        robot: set[int] = set()
        for j in ids:
            b = int(model.jnt_bodyid[j])
            if parent[b] != 0:
                robot.add(int(parent[b]))
            for c in range(model.nbody):  # subtree of b
                a = c
                while a != 0 and a != b:
                    a = int(parent[a])
                if a == b:
                    robot.add(c)
        body_names = {name(mujoco.mjtObj.mjOBJ_BODY, b): b for b in range(model.nbody)}
        robot_names = sorted(name(mujoco.mjtObj.mjOBJ_BODY, b) for b in robot)
        ignored: set[tuple[int, int]] = set()
        ign_names = []
        for pair in ignore:
            ids2 = []
            for bn in pair:
                if bn not in body_names or body_names[bn] not in robot:
                    raise DesignError(
                        f"{where}: ignore: {bn!r} is not a body of the robot in {path.name}; "
                        f"its robot bodies are {robot_names}"
                    )
                ids2.append(body_names[bn])
            ignored.add((min(ids2), max(ids2)))
            ign_names.append((pair[0], pair[1]))
        self.ignore = tuple(ign_names)
        excluded = {(int(s) >> 16, int(s) & 0xFFFF) for s in model.exclude_signature}
        excluded |= {(b, a) for a, b in excluded}

        def adjacent(a: int, b: int) -> bool:
            wa, wb = int(weld[a]), int(weld[b])
            return wa == wb or int(weld[parent[wa]]) == wb or int(weld[parent[wb]]) == wa

        geoms = [g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in robot]
        by_pair: dict[tuple[int, int], list[tuple[int, int]]] = {}
        for x, g1 in enumerate(geoms):
            for g2 in geoms[x + 1 :]:
                b1, b2 = int(model.geom_bodyid[g1]), int(model.geom_bodyid[g2])
                key = (min(b1, b2), max(b1, b2))
                if adjacent(b1, b2) or key in ignored or (b1, b2) in excluded:
                    continue
                by_pair.setdefault(key, []).append((g1, g2))
        others = {bn: b for bn, b in body_names.items() if b not in robot and b != 0}
        fixed: set[int] = set()
        for bn in obstacles:
            if bn not in others:
                raise DesignError(
                    f"{where}: obstacles: {bn!r} is not a body outside the robot in {path.name}; "
                    f"its other bodies are {sorted(others)}"
                )
            fixed.add(others[bn])
        self.obstacles = tuple(obstacles)
        for g2 in (g for g in range(model.ngeom) if int(model.geom_bodyid[g]) in fixed):
            for g1 in geoms:
                b1, b2 = int(model.geom_bodyid[g1]), int(model.geom_bodyid[g2])
                key = (min(b1, b2), max(b1, b2))
                if key not in ignored and (b1, b2) not in excluded:
                    by_pair.setdefault(key, []).append((g1, g2))
        self._set_pairs(by_pair)
        mujoco.mj_kinematics(model, self._data)
        for g1, g2 in self._g:
            try:
                mujoco.mj_geomDistance(model, self._data, int(g1), int(g2), self.margin, None)
            except Exception as err:
                raise DesignError(
                    f"{where}: no distance between geoms {name(mujoco.mjtObj.mjOBJ_GEOM, int(g1))!r} and "
                    f"{name(mujoco.mjtObj.mjOBJ_GEOM, int(g2))!r} of {path.name}: {_first_line(err)}"
                ) from None
        auto: list[tuple[int, int]] = []
        if self._g.shape[0]:
            rng = np.random.default_rng(AUTO_SEED)
            q = rng.uniform(limits[:, 0], limits[:, 1], size=(AUTO_SAMPLES, h))
            always = np.all(self.distances(q) < self.margin, axis=0)
            auto = [bp for bp, a in zip(self._body_pairs, always, strict=True) if a]
            if auto:
                self._set_pairs({bp: v for bp, v in by_pair.items() if bp not in auto})
        self.auto_ignored = tuple(
            (name(mujoco.mjtObj.mjOBJ_BODY, a), name(mujoco.mjtObj.mjOBJ_BODY, b)) for a, b in auto
        )
        self.pairs = tuple(
            (name(mujoco.mjtObj.mjOBJ_BODY, a), name(mujoco.mjtObj.mjOBJ_BODY, b)) for a, b in self._body_pairs
        )

    def _set_pairs(self, by_pair: dict[tuple[int, int], list[tuple[int, int]]]) -> None:
        self._body_pairs = sorted(by_pair)
        g = [gp for bp in self._body_pairs for gp in by_pair[bp]]
        self._g = np.array(g, dtype=int).reshape(-1, 2)
        self._owner = np.array([k for k, bp in enumerate(self._body_pairs) for _ in by_pair[bp]], dtype=int)

    @property
    def files(self) -> tuple[Path, ...]:
        """The scene and every file it names (meshes, textures, height fields, includes):
        the inputs a command's outputs must not replace."""
        from calib.mjcf_import import model_files

        return (self.scene, *(Path(f) for f in model_files(self.scene)))

    def __repr__(self) -> str:
        return f"CollisionCheck({str(self.scene)!r}, {len(self.pairs)} body pairs, margin {self.margin:g} m)"

    @property
    def notes(self) -> tuple[str, ...]:
        """Messages for the user: automatically ignored pairs, nothing to check."""
        out = []
        if self.auto_ignored:
            out.append(
                f"collision: {self.scene.name}: body pairs in contact at every sampled pose are not checked "
                f"(overlaps built into the geometry; add them to [collision] ignore to silence this): "
                + ", ".join(f"{a}/{b}" for a, b in self.auto_ignored)
            )
        if not self.pairs:
            out.append(
                f"collision: {self.scene.name}: no pair of non-adjacent robot bodies carries geoms; "
                "the self-collision veto never rejects a pose"
            )
        return tuple(out)

    def _rows(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.ndim == 1:
            q = q[None]
        if q.ndim != 2 or q.shape[1] != self._qadr.size:
            raise DesignError(f"collision: expected joint values of shape (N, {self._qadr.size}), got {q.shape}")
        return q

    def _pose(self, row: np.ndarray, kinematics) -> None:
        d = self._data
        d.qpos[:] = self._model.qpos0
        d.qpos[self._qadr] = row
        kinematics(self._model, d)

    def distances(self, q: np.ndarray, distmax: float | None = None) -> np.ndarray:
        """Smallest signed distance of each checked body pair [m], shape (N, len(pairs)).

        Distances above ``distmax`` (default: the margin) are reported as ``distmax``.
        """
        q = self._rows(q)
        dm = self.margin if distmax is None else float(distmax)
        G = self._g.shape[0]
        out = np.full((q.shape[0], len(self._body_pairs)), dm)
        if G == 0:
            return out
        dist = np.empty(G)
        import mujoco

        geom_distance = mujoco.mj_geomDistance
        m, d = self._model, self._data
        for k in range(q.shape[0]):
            self._pose(q[k], mujoco.mj_kinematics)
            for p in range(G):
                dist[p] = geom_distance(m, d, int(self._g[p, 0]), int(self._g[p, 1]), dm, None)
            np.minimum.at(out[k], self._owner, dist)
        return out

    def collides(self, q: np.ndarray) -> np.ndarray:
        """Per pose: some checked pair is closer than the margin, shape (N,) bool.

        Rows with a non-finite value count as colliding.
        """
        q = self._rows(q)
        out = np.zeros(q.shape[0], dtype=bool)
        G = self._g.shape[0]
        if G == 0:
            out[~np.all(np.isfinite(q), axis=1)] = True
            return out
        pairs = [(int(a), int(b)) for a, b in self._g]
        import mujoco

        geom_distance = mujoco.mj_geomDistance
        m, d, margin = self._model, self._data, self.margin
        for k in range(q.shape[0]):
            if not np.all(np.isfinite(q[k])):
                out[k] = True
                continue
            self._pose(q[k], mujoco.mj_kinematics)
            for a, b in pairs:
                if geom_distance(m, d, a, b, margin, None) < margin:
                    out[k] = True
                    break
        return out

    def contacts(self, q: np.ndarray) -> tuple[tuple[str, str], ...]:
        """Body pairs of one pose (shape (h,)) closer than the margin, for messages."""
        dist = self.distances(self._rows(q)[:1])[0]
        return tuple(p for p, x in zip(self.pairs, dist, strict=True) if x < self.margin)


__all__ = ["AUTO_SAMPLES", "CollisionCheck"]
