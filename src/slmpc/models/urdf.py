"""Rigid arms described by a URDF, with their dynamics computed by Pinocchio.

:class:`UrdfArm` is a :class:`~slmpc.models.rigid.RigidArm` whose terms of the
manipulator equation

    D(q) q'' + C(q, q') q' + F_v q' + g(q) = tau (+ tau_ext)

come from Pinocchio's rigid-body algorithms: ``D`` by CRBA, ``C`` by
``computeCoriolisMatrix`` (the Christoffel form, so ``D' - 2 C`` is skew), ``g`` by
``computeGeneralizedGravity``, forward dynamics by ABA and the analytic Jacobians of
the Taylor linearization by ``computeABADerivatives``. Viscous friction ``F_v`` is the
URDF's ``<dynamics damping>`` (Pinocchio's ``model.damping``; its algorithms do not
apply it, so it is added here), effort limits are the input bounds and position
limits are exposed as ``UrdfArm.q_min``, ``UrdfArm.q_max`` (the natural
command bounds of an inner PD) and velocity limits as ``UrdfArm.qd_max`` (with the
position limits, the MPC's default joint limits).

Joints that are not controlled are *locked* (``pin.buildReducedModel``) at a fixed
value: one arm of a two-arm robot, or an arm without its gripper fingers.

Pinocchio works on one configuration at a time; stacked inputs ``(..., n)`` loop over
the leading dimensions in Python. One ``data`` workspace per arm is made once and
reused, so a single-state call allocates only its result.
"""

from __future__ import annotations

import math
import os
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from .._optional import require
from .._validate import as_array, bounds_pair, checked_keywords, positive_float
from ..errors import ArgumentTypeError, ParameterError, ShapeError, unknown_option
from .base import JointBlock
from .rigid import PlanarChain, RigidArm

#: Pinocchio reports "no limit" as the largest double; larger magnitudes read as infinite
_NO_LIMIT = 1e10


def _pin():
    return require("pinocchio", "URDF models (from_urdf)")


def scale_urdf_masses(text: str, factor: float) -> str:
    """The URDF ``text`` with every ``<inertial>``'s mass and inertia tensor times ``factor``."""
    import xml.etree.ElementTree as ET

    try:
        root = ET.fromstring(text)
    except ET.ParseError as exc:
        raise ParameterError(f"urdf is not valid XML: {exc}") from None
    for inertial in root.iter("inertial"):
        mass = inertial.find("mass")
        if mass is not None and "value" in mass.attrib:
            mass.set("value", repr(float(mass.get("value")) * factor))
        tensor = inertial.find("inertia")
        if tensor is not None:
            for key in ("ixx", "ixy", "ixz", "iyy", "iyz", "izz"):
                if key in tensor.attrib:
                    tensor.set(key, repr(float(tensor.get(key)) * factor))
    return ET.tostring(root, encoding="unicode")


def _read_urdf(source) -> tuple[str, Path | None]:
    """``(urdf_text, directory_of_the_file or None)`` from a path or a URDF string."""
    if isinstance(source, Path) or (isinstance(source, str) and not source.lstrip().startswith("<")):
        path = Path(source).expanduser()
        if not path.is_file():
            raise ParameterError(f"urdf path {str(path)!r} is not a file")
        return path.read_text(), path.resolve().parent
    if isinstance(source, str):
        return source, None
    raise ArgumentTypeError(f"urdf must be a path or a URDF string, got {type(source).__name__}")


def _gravity_vector(gravity) -> np.ndarray | None:
    if gravity is None:
        return None
    if isinstance(gravity, (int, float)) and not isinstance(gravity, bool):
        return np.array([0.0, 0.0, -positive_float(gravity, "gravity", allow_zero=True)])
    return as_array(gravity, "gravity", (3,))


def _joints_to_lock(movable, joints, locked, q_lock) -> set[str]:
    """The joints :meth:`UrdfArm.from_urdf` locks, after checking ``joints``, ``locked``, ``q_lock``."""
    for label, group in (("joints", joints), ("locked", locked)):
        if group is not None and (isinstance(group, str) or not hasattr(group, "__iter__")
                                  or not all(isinstance(g, str) for g in group)):
            raise ArgumentTypeError(f"{label} must be a sequence of joint names, got {group!r}")
        for jn in group or ():
            if jn not in movable:
                raise unknown_option(f"joint in {label}", jn, movable)
    locked_set = set(locked or ())
    if joints is not None:
        both = sorted(locked_set & set(joints))
        if both:
            raise ParameterError(f"joints {both} are named both in joints and in locked")
        locked_set |= set(movable) - set(joints)
    if q_lock is not None and not isinstance(q_lock, dict):
        raise ArgumentTypeError(f"q_lock must be a dict of joint name -> value, got {type(q_lock).__name__}")
    for jn in q_lock or {}:
        if jn not in locked_set:
            raise ParameterError(f"q_lock names joint {jn!r}, which is not locked (locked: {sorted(locked_set)})")
    return locked_set


def _lock_configuration(pin, full, locked, q_lock: dict):
    """``(q_ref, lock_values)``: the full model's configuration with each locked joint at its
    ``q_lock`` value (default 0) clipped into its limits, and those values by name
    (``None`` for a multi-dof joint, which stays at neutral)."""
    q_ref = pin.neutral(full)
    lock_values = {}
    for jn in locked:
        jm = full.joints[full.getJointId(jn)]
        if jm.nq != 1:
            lock_values[jn] = None
            continue
        i = jm.idx_q
        value = float(q_lock.get(jn, 0.0))
        value = min(max(value, full.lowerPositionLimit[i]), full.upperPositionLimit[i])
        q_ref[i] = value
        lock_values[jn] = value
    return q_ref, lock_values


class UrdfArm(RigidArm):
    """A fixed-base arm from a URDF, dynamics by Pinocchio.

    Build it with :meth:`from_urdf` (or :func:`slmpc.robots.from_urdf`).

    Attributes
    ----------
    n : int
        Controlled joints; ``x = [q, q']`` is ``(2 n,)``, ``u = tau`` is ``(n,)``.
    joint_names : tuple of str
        The controlled joints, in the order of ``q`` (the URDF tree's depth-first order).
    locked : dict of str to float
        The locked joints and the value each is held at.
    friction : (n,) array
        Viscous friction [N m s/rad] (the diagonal of ``F_v``).
    armature : (n,) array
        Rotor inertia added to the diagonal of ``D`` (Pinocchio's ``model.armature``).
    q_min, q_max : (n,) arrays
        Position limits (``-inf``/``inf`` where the URDF gives none).
    qd_max : (n,) array
        Velocity limits ``|q'| <= qd_max`` (``inf`` where the URDF gives none or 0);
        with the position limits, the MPC's state limits by default
        (``MPC(limits="soft")``, :mod:`slmpc.problem.limits`).
    gravity_vector : (3,) array
        Gravity in the world frame [m/s^2].
    pin_model
        The (reduced) ``pinocchio.Model``; ``pin_data`` is its workspace.
    urdf : str
        The URDF text the arm came from (a MuJoCo plant is built from it).
    urdf_dir : Path or None
        The URDF's directory (for ``package://`` and relative mesh paths).
    """

    @checked_keywords
    def __init__(self, pin_model, *, friction=None, tau_max=None, locked=None, urdf: str = "",
                 urdf_dir: Path | None = None, package_dirs=(), name: str = "urdf"):
        pin = _pin()
        if not isinstance(pin_model, pin.Model):
            raise ArgumentTypeError(f"pin_model must be a pinocchio.Model, got {type(pin_model).__name__}")
        names = []
        for j in range(1, pin_model.njoints):
            joint = pin_model.joints[j]
            if joint.nq != 1 or joint.nv != 1:
                raise ParameterError(
                    f"joint {pin_model.names[j]!r} ({joint.shortname()}) has nq={joint.nq}, nv={joint.nv}; "
                    "UrdfArm supports one-degree-of-freedom joints with nq = nv = 1 (revolute, prismatic): "
                    "lock it, or make a continuous joint revolute with limits"
                )
            names.append(pin_model.names[j])
        if not names:
            raise ParameterError("the URDF model has no joint left to control (all are fixed or locked)")
        n = len(names)
        self.pin_model = pin_model
        self.pin_data = pin_model.createData()
        self.joint_names = tuple(names)
        self.locked = dict(locked or {})
        self.urdf = urdf
        self.urdf_dir = urdf_dir
        if isinstance(package_dirs, (str, Path)):
            package_dirs = (package_dirs,)
        if not hasattr(package_dirs, "__iter__") or not all(isinstance(p, (str, Path)) for p in package_dirs):
            raise ArgumentTypeError(f"package_dirs must be a sequence of paths, got {package_dirs!r}")
        self.package_dirs = tuple(Path(p) for p in package_dirs)
        damping = np.array(pin_model.damping, dtype=float)
        if friction is None:
            friction = damping
        if tau_max is None:
            effort = np.array(pin_model.effortLimit, dtype=float)
            tau_max = np.where((effort > 0) & (effort < _NO_LIMIT), effort, np.inf)
            self._init_rigid(n, friction, None, name)
            self.u_min, self.u_max = bounds_pair(-tau_max, tau_max, n, names=("-tau_max", "tau_max"))
        else:
            self._init_rigid(n, friction, tau_max, name)
        self.partition = tuple(JointBlock(nm, (j, n + j), (j,)) for j, nm in enumerate(names))
        lo = np.array(pin_model.lowerPositionLimit, dtype=float)
        hi = np.array(pin_model.upperPositionLimit, dtype=float)
        self.q_min = np.where(lo > -_NO_LIMIT, lo, -np.inf)
        self.q_max = np.where(hi < _NO_LIMIT, hi, np.inf)
        speed = np.array(pin_model.velocityLimit, dtype=float)
        self.qd_max = np.where((speed > 0) & (speed < _NO_LIMIT), speed, np.inf)
        self.armature = np.array(pin_model.armature, dtype=float)
        self.gravity_vector = np.array(pin_model.gravity.linear, dtype=float)
        self._Fv = np.diag(self.friction)

    # -- construction -------------------------------------------------------------------
    @classmethod
    @checked_keywords
    def from_urdf(cls, urdf, joints=None, locked=None, friction=None, tau_max=None, q_lock=None,
                  gravity=None, package_dirs=(), name: str | None = None, mass_scale: float = 1.0) -> UrdfArm:
        """Load a fixed-base arm from a URDF, locking the joints that are not controlled.

        Parameters
        ----------
        urdf : str or Path
            Path of a ``.urdf`` file, or the URDF text itself.
        joints : sequence of str, optional
            The joints to control; every other movable joint is locked. Default: all
            movable joints not in ``locked``. ``q`` follows the URDF tree's order,
            whatever order they are given in (see ``joint_names``).
        locked : sequence of str, optional
            Joints to lock (with ``joints`` given, the rest are locked anyway; naming a
            joint in both is an error).
        friction : float or (n,) array, optional
            Viscous friction per controlled joint [N m s/rad]; default the URDF's
            ``<dynamics damping>``.
        tau_max : float or (n,) array, optional
            Symmetric torque limits; default the URDF's effort limits (none where the
            URDF gives 0).
        q_lock : dict of str to float, optional
            The value each locked joint is held at; default 0 (Pinocchio's neutral
            configuration), clipped into the joint's limits.
        gravity : float or (3,) array, optional
            Gravitational acceleration: a magnitude along ``-z`` or a vector; default
            the URDF convention, 9.81 along ``-z``.
        package_dirs : sequence of path, optional
            Where ``package://`` mesh paths are looked for (meshes matter only for
            rendering; dynamics never loads them).
        name : str, optional
        mass_scale : float
            Every link's mass and rotational inertia multiplied by this factor
            (default 1): a robot heavier or lighter than its URDF says, for model
            mismatch (``[plant] mass_scale = 1.15``); the URDF text itself is scaled,
            so a MuJoCo plant built from the arm is scaled alike.

        Returns
        -------
        UrdfArm
        """
        pin = _pin()
        text, directory = _read_urdf(urdf)
        if mass_scale != 1.0:
            text = scale_urdf_masses(text, positive_float(mass_scale, "mass_scale"))
        try:
            full = pin.buildModelFromXML(text)
        except Exception as exc:  # Pinocchio raises plain ValueError/RuntimeError on bad URDFs
            raise ParameterError(f"urdf could not be parsed by Pinocchio: {exc}") from None
        movable = [full.names[j] for j in range(1, full.njoints)]
        locked_set = _joints_to_lock(movable, joints, locked, q_lock)
        q_ref, lock_values = _lock_configuration(pin, full, sorted(locked_set, key=movable.index), q_lock or {})
        ids = [full.getJointId(jn) for jn in lock_values]
        model = pin.buildReducedModel(full, ids, q_ref) if ids else full
        g = _gravity_vector(gravity)
        if g is not None:
            model.gravity.linear = g
        label = name or f"urdf({full.name or 'robot'})"
        return cls(model, friction=friction, tau_max=tau_max, locked=lock_values, urdf=text, urdf_dir=directory,
                   package_dirs=package_dirs, name=label)

    # -- batching -----------------------------------------------------------------------
    def _map(self, fn, tail: tuple[int, ...], *arrays):
        """Apply ``fn`` (one configuration) over the stacked leading dimensions."""
        arrays = [np.asarray(a, dtype=float) for a in arrays]
        for a in arrays:
            if a.ndim == 0 or a.shape[-1] != self.n:
                raise ShapeError(f"joint-space argument has shape {a.shape}, expected (..., {self.n})")
        lead = np.broadcast_shapes(*(a.shape[:-1] for a in arrays))
        if not lead:
            return fn(*(np.ascontiguousarray(a) for a in arrays))
        flat = [np.broadcast_to(a, lead + (self.n,)).reshape(-1, self.n) for a in arrays]
        out = np.empty((flat[0].shape[0],) + tail)
        for i in range(out.shape[0]):
            out[i] = fn(*(np.ascontiguousarray(f[i]) for f in flat))
        return out.reshape(lead + tail)

    # -- the manipulator equation -------------------------------------------------------
    def _mass(self, q):
        import pinocchio as pin

        M = pin.crba(self.pin_model, self.pin_data, q)
        return np.triu(M) + np.triu(M, 1).T

    def mass_matrix(self, q):
        """``D(q)`` by CRBA (armature included), symmetrized: ``(..., n) -> (..., n, n)``."""
        return self._map(self._mass, (self.n, self.n), q)

    def _coriolis(self, q, qd):
        import pinocchio as pin

        return pin.computeCoriolisMatrix(self.pin_model, self.pin_data, q, qd).copy()

    def coriolis_matrix(self, q, qd):
        """``C(q, q')`` by ``computeCoriolisMatrix``: ``(..., n), (..., n) -> (..., n, n)``."""
        return self._map(self._coriolis, (self.n, self.n), q, qd)

    def _gravity(self, q):
        import pinocchio as pin

        return pin.computeGeneralizedGravity(self.pin_model, self.pin_data, q).copy()

    def gravity(self, q):
        """``g(q)`` by ``computeGeneralizedGravity``: ``(..., n) -> (..., n)``."""
        return self._map(self._gravity, (self.n,), q)

    def gravity_jacobian(self, q):
        """``dg/dq`` (``(n, n)``) by ``computeGeneralizedGravityDerivatives``."""
        import pinocchio as pin

        q = np.ascontiguousarray(q, dtype=float)
        return np.array(pin.computeGeneralizedGravityDerivatives(self.pin_model, self.pin_data, q))

    def _potential(self, q):
        import pinocchio as pin

        return pin.computePotentialEnergy(self.pin_model, self.pin_data, q)

    def potential_energy(self, q):
        """Gravitational potential energy ``-sum m_i g . c_i(q)`` [J]: ``(..., n) -> (...)``."""
        return self._map(self._potential, (), q)

    def _aba(self, q, qd, tau):
        import pinocchio as pin

        return pin.aba(self.pin_model, self.pin_data, q, qd, tau - self.friction * qd)

    def acceleration(self, q, qd, tau, tau_ext=None):
        """Forward dynamics by ABA: ``q'' = D^-1 (tau + tau_ext - C q' - F_v q' - g)``."""
        tau = np.asarray(tau, dtype=float)
        if tau_ext is not None:
            tau = tau + np.asarray(tau_ext, dtype=float)
        return self._map(self._aba, (self.n,), q, qd, tau)

    def dynamics(self, x, u, tau_ext=None):
        """``x' = [q', q'']`` for ``x (..., 2n)``, ``u = tau (..., n)``."""
        x = np.asarray(x, dtype=float)
        if x.shape[-1:] != (self.nx,):
            raise ShapeError(f"x has shape {x.shape}, expected (..., {self.nx})")
        q, qd = x[..., : self.n], x[..., self.n :]
        return np.concatenate([qd, self.acceleration(q, qd, u, tau_ext)], axis=-1)

    def factorized(self, x):
        """Corrected eq. (2.3) with ``D^-1`` from Pinocchio's ``computeMinverse``."""
        import pinocchio as pin

        x = self.check_state(x)
        n = self.n
        q, qd = np.ascontiguousarray(x[:n]), np.ascontiguousarray(x[n:])
        Minv = pin.computeMinverse(self.pin_model, self.pin_data, q)
        Dinv = np.triu(Minv) + np.triu(Minv, 1).T
        A = np.zeros((2 * n, 2 * n))
        A[:n, n:] = np.eye(n)
        A[n:, n:] = -Dinv @ (self._coriolis(q, qd) + self._Fv)
        B = np.zeros((2 * n, n))
        B[n:, :] = Dinv
        c = np.zeros(2 * n)
        c[n:] = -Dinv @ self._gravity(q)
        return A, B, c

    def jacobian(self, x, u, eps: float | None = None):
        """Analytic ``(df/dx, df/du)`` from ``computeABADerivatives``.

        With ``q'' = ABA(q, q', tau - F_v q')``: ``dq''/dq = ABA_q``,
        ``dq''/dq' = ABA_v - D^-1 F_v``, ``dq''/du = D^-1``. ``eps`` is ignored
        (kept for the signature of :meth:`~slmpc.models.base.Model.jacobian`).

        Returns
        -------
        Jx : (nx, nx) array
        Ju : (nx, nu) array
        """
        import pinocchio as pin

        x = self.check_state(x)
        u = as_array(u, "u", (self.nu,))
        n = self.n
        q, qd = np.ascontiguousarray(x[:n]), np.ascontiguousarray(x[n:])
        dq, dv, Minv = pin.computeABADerivatives(self.pin_model, self.pin_data, q, qd, u - self.friction * qd)
        Dinv = np.triu(Minv) + np.triu(Minv, 1).T
        Jx = np.zeros((2 * n, 2 * n))
        Jx[:n, n:] = np.eye(n)
        Jx[n:, :n] = dq
        Jx[n:, n:] = dv - Dinv @ self._Fv
        Ju = np.zeros((2 * n, n))
        Ju[n:] = Dinv
        return Jx, Ju

    # -- kinematics ---------------------------------------------------------------------
    def _joint_origins(self, q):
        import pinocchio as pin

        pin.forwardKinematics(self.pin_model, self.pin_data, q)
        return np.array([self.pin_data.oMi[j].translation for j in range(1, self.pin_model.njoints)])

    def joint_positions(self, q) -> np.ndarray:
        """World positions of each controlled joint's origin: ``(..., n) -> (..., n, 3)``."""
        return self._map(self._joint_origins, (self.n, 3), q)

    def clip_to_limits(self, q) -> np.ndarray:
        """``q`` clipped into the position limits."""
        return np.clip(np.asarray(q, dtype=float), self.q_min, self.q_max)


# -- a URDF of a planar chain (for cross-validation and export) ---------------------------

def planar_chain_urdf(arm: PlanarChain, limit: float = 2 * math.pi) -> str:
    """The URDF of a :class:`~slmpc.models.rigid.PlanarChain` with the same parameters.

    Links lie along their local ``x`` axis, joints turn about ``z``; with gravity along
    ``-y`` (``from_urdf(..., gravity=[0, -g, 0])``) this is slmpc's convention (angles
    from the horizontal, joint ``j`` relative to link ``j - 1``). Each link's inertia
    about its centre of mass is ``inertia`` about every axis (only ``z`` matters in the
    plane). Joints are revolute with limits ``+-limit`` and effort ``tau_max``.

    Parameters
    ----------
    arm : PlanarChain
    limit : float
        Position limit of every joint [rad].

    Returns
    -------
    str
    """
    if not isinstance(arm, PlanarChain):
        raise ArgumentTypeError(f"arm must be a PlanarChain, got {type(arm).__name__}")
    effort = np.where(np.isfinite(arm.u_max), arm.u_max, 0.0)
    robot = ET.Element("robot", name=arm.name.replace("(", "_").replace(")", ""))
    ET.SubElement(robot, "link", name="base")
    parent = "base"
    for j in range(arm.n):
        link = ET.SubElement(robot, "link", name=f"link{j + 1}")
        inertial = ET.SubElement(link, "inertial")
        ET.SubElement(inertial, "origin", xyz=f"{float(arm.lc[j])!r} 0 0", rpy="0 0 0")
        ET.SubElement(inertial, "mass", value=repr(float(arm.m[j])))
        I = repr(float(arm.inertia[j]))
        ET.SubElement(inertial, "inertia", ixx=I, iyy=I, izz=I, ixy="0", ixz="0", iyz="0")
        joint = ET.SubElement(robot, "joint", name=arm.partition[j].name, type="revolute")
        ET.SubElement(joint, "parent", link=parent)
        ET.SubElement(joint, "child", link=f"link{j + 1}")
        offset = 0.0 if j == 0 else float(arm.l[j - 1])
        ET.SubElement(joint, "origin", xyz=f"{offset!r} 0 0", rpy="0 0 0")
        ET.SubElement(joint, "axis", xyz="0 0 1")
        ET.SubElement(joint, "limit", lower=repr(-limit), upper=repr(limit), effort=repr(float(effort[j])),
                      velocity="100")
        ET.SubElement(joint, "dynamics", damping=repr(float(arm.friction[j])), friction="0")
        parent = f"link{j + 1}"
    return ET.tostring(robot, encoding="unicode")


def resolve_mesh_path(filename: str, urdf_dir: Path | None, package_dirs=()) -> Path | None:
    """The file a URDF mesh ``filename`` names (``package://pkg/rest``, ``file://``, relative).

    ``package://pkg/rest`` is looked for as ``D/pkg/rest`` and, where ``D`` is itself
    named ``pkg``, ``D/rest``, for each ``D`` in ``package_dirs``, the URDF's directory
    and its ancestors, and ``ROS_PACKAGE_PATH``. Returns None when nothing exists.
    """
    if filename.startswith("file://"):
        p = Path(filename[len("file://"):])
        return p if p.is_file() else None
    if not filename.startswith("package://"):
        p = Path(filename)
        if not p.is_absolute() and urdf_dir is not None:
            p = urdf_dir / p
        return p if p.is_file() else None
    pkg, _, rest = filename[len("package://"):].partition("/")
    roots = [Path(d) for d in package_dirs]
    if urdf_dir is not None:
        roots += [urdf_dir, *urdf_dir.parents]
    roots += [Path(d) for d in os.environ.get("ROS_PACKAGE_PATH", "").split(os.pathsep) if d]
    for root in roots:
        for cand in (root / pkg / rest, root / rest if root.name == pkg else None):
            if cand is not None and cand.is_file():
                return cand
    return None


__all__ = ["UrdfArm", "planar_chain_urdf", "resolve_mesh_path"]
