"""A faster MJX physics step for the particle-lattice scenes: the same result as ``mjx.step``.

``mjx.step`` computes every term of a general model. Our scenes are a special case: every joint
is a world-axis slide (the bodies only translate), the lattice edges are two-site spatial tendons
held by tendon-equality constraints, grippers are ``connect`` equalities and all contacts are
frictionless (``condim=1``). Then every point Jacobian is constant and a constraint row touches
at most two bodies: six of the ``nv`` (150-180) columns. ``mjx.step`` instead builds

* two point Jacobians per tendon per step (``smooth.tendon``), a dense ``(ntendon, nv)`` tendon
  Jacobian, and with it ``tendon_armature`` / ``tendon_bias`` although every armature is 0;
* two point Jacobians per contact and per connect row (``constraint.make_constraint``) and a
  dense ``(nefc, nv)`` constraint Jacobian that the CG solver reads twice per iteration. Under
  ``vmap`` at B = 32 that matrix is 6-9 MB, more than the CPU's cache: the solver is memory-bound.

:func:`make_step` checks the conditions on the ``MjModel`` once. When they hold it returns a step
whose constraint Jacobian is a :class:`ConstraintJacobian`: the equality rows (fixed bodies) as a
:class:`RowSparse` (``vals``, ``cols`` of shape ``(rows, 6)``: the two bodies' three slide dofs,
from constant per-body tables), the contact rows (bodies found at run time) as a dense block.
MJX's own solver uses it through ``@`` and ``.T @`` (the only operations its CG path applies to
``efc_J``; for the Newton solver the rows are densified first). Both products are fixed-order
gathers, sums and dense products (no scatter), so an environment's result does not depend on the
batch it runs in. The tendon stage computes lengths only, and the passive stage only the dof
damping (tendon springs, dampers and armature are required to be 0). Every
other stage is MJX's own (``mujoco.mjx._src`` of the pinned mujoco-mjx version), so results
differ from ``mjx.step`` by float32 summation order only; a test compares trajectories on both
scenes. Models outside the supported set get ``mjx.step`` itself.

The step ignores ``xfrc_applied`` (the env never applies Cartesian forces; ``qfrc_applied``
counts). The returned ``Data`` keeps the incoming ``efc_J``, ``ten_J``, ``ten_velocity`` and
``actuator_velocity`` (zeros after ``make_data``) and does not update the visualisation-only
tendon wrap points; ``qpos``, ``qvel``, ``qacc``, ``ten_length``, ``efc_force``,
``qfrc_constraint`` and everything the next step reads are as in ``mjx.step``.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct
from mujoco import mjx
from mujoco.mjx._src import collision_driver, constraint, forward, smooth, solver

_SLIDE = int(mujoco.mjtJoint.mjJNT_SLIDE)
_WRAP_SITE = int(mujoco.mjtWrap.mjWRAP_SITE)
_EQ = mujoco.mjtEq
_DSBL = mujoco.mjtDisableBit
_DOFS = 3  # dofs per body in a row's table (a translating body has at most three)


def two_site_slide_tendons(m: mujoco.MjModel) -> bool:
    """True when every tendon is one straight two-site segment and every joint is a slide."""
    return bool(m.ntendon > 0 and np.all(m.jnt_type == _SLIDE) and np.all(m.tendon_num == 2)
                and np.all(m.wrap_type == _WRAP_SITE))


@struct.dataclass
class RowSparse:
    """A ``(rows, nv)`` matrix with at most ``W`` non-zeros per row at FIXED columns:
    ``M[r, cols[r, w]] += vals[r, w]``. ``M @ v`` gathers ``v`` at ``cols``; ``M.T @ f`` gathers
    the products ``vals * f`` of each column through ``tcols`` (built once from ``cols``), so
    both are fixed-order sums: no scatter, the same result at any batch size. Build it with
    :meth:`build`."""

    vals: jax.Array  # (rows, W)
    cols: jax.Array  # (rows, W) int32
    tcols: jax.Array  # (nv, L) int32: entries (flat index into vals) of each column, padded
    nv: int = struct.field(pytree_node=False)

    @staticmethod
    def build(vals: jax.Array, cols: np.ndarray, nv: int, real: np.ndarray | None = None):
        """``cols`` must be concrete (numpy); ``real (rows, W)`` marks the entries that can be
        non-zero (default all): the others are left out of ``M.T @ f``."""
        cols = np.asarray(cols, np.int32)
        real = np.ones(cols.shape, bool) if real is None else np.asarray(real, bool)
        flat = np.nonzero(real.ravel())[0]
        col = cols.ravel()[flat]
        order = np.argsort(col, kind="stable")
        flat, col = flat[order], col[order]
        counts = np.bincount(col, minlength=nv)
        tcols = np.full((nv, max(1, counts.max(initial=0))), cols.size, np.int32)  # pad: a 0
        start = np.concatenate([[0], np.cumsum(counts)[:-1]])
        tcols[col, np.arange(col.size) - start[col]] = flat
        return RowSparse(vals=vals, cols=jnp.asarray(cols), tcols=jnp.asarray(tcols), nv=nv)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.vals.shape[0], self.nv)

    def __matmul__(self, v: jax.Array) -> jax.Array:
        return jnp.sum(self.vals * v[self.cols], axis=-1)

    def rmatmul(self, f: jax.Array) -> jax.Array:
        """``M.T @ f``."""
        prod = jnp.concatenate([(self.vals * f[:, None]).ravel(), jnp.zeros(1, self.vals.dtype)])
        return jnp.sum(prod[self.tcols], axis=-1)

    def dense(self) -> jax.Array:
        rows = jnp.arange(self.vals.shape[0])[:, None]
        return jnp.zeros(self.shape, self.vals.dtype).at[rows, self.cols].add(self.vals)


@struct.dataclass
class ConstraintJacobian:
    """``efc_J`` as rows ``[sparse; dense]``: the equality rows (fixed columns) as a
    :class:`RowSparse`, the contact rows (their bodies change) as a dense ``(ncon, nv)`` block
    (either may have 0 rows). Supports ``J @ v``, ``J.T @ f`` (all MJX's CG solver does with
    ``efc_J``) and :meth:`dense`."""

    sparse: RowSparse
    contact: jax.Array  # (ncon rows, nv)

    @property
    def shape(self) -> tuple[int, int]:
        return (self.sparse.shape[0] + self.contact.shape[0], self.sparse.nv)

    @property
    def size(self) -> int:
        return self.shape[0] * self.shape[1]

    def __matmul__(self, v: jax.Array) -> jax.Array:
        return jnp.concatenate([self.sparse @ v, self.contact @ v])

    @property
    def T(self) -> _Transposed:  # noqa: N802 (numpy's name)
        return _Transposed(self)

    def dense(self) -> jax.Array:
        return jnp.concatenate([self.sparse.dense(), self.contact])


@struct.dataclass
class _Transposed:
    j: ConstraintJacobian

    def __matmul__(self, f: jax.Array) -> jax.Array:
        n = self.j.sparse.shape[0]
        return self.j.sparse.rmatmul(f[:n]) + self.j.contact.T @ f[n:]


def _body_tables(m: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray] | None:
    """``dofs (nbody, 3)`` and ``axes (nbody, 3, 3)``: the point Jacobian of body ``b`` is
    ``J[:, dofs[b, i]] += axes[b, i]`` (world axes of the slide dofs on its kinematic chain;
    padding entries have a zero axis). None if a body's chain has more than three dofs.

    With slide joints only, no body rotates, so the point Jacobian is the same for every point
    of a body and every configuration: it is read once from MuJoCo C at ``qpos0``.
    """
    d = mujoco.MjData(m)
    mujoco.mj_forward(m, d)
    dofs = np.zeros((m.nbody, _DOFS), np.int32)
    axes = np.zeros((m.nbody, _DOFS, 3))
    jac = np.zeros((3, m.nv))
    for b in range(m.nbody):
        mujoco.mj_jacBody(m, d, jac, None, b)
        nz = np.nonzero(np.any(jac != 0, axis=0))[0]
        if nz.size > _DOFS:
            return None
        dofs[b, :nz.size] = nz
        axes[b, :nz.size] = jac[:, nz].T
    return dofs, axes


def _unsupported(m: mujoco.MjModel, tables) -> str | None:
    """Why the row-sparse step does not apply to ``m`` with ``_body_tables(m)`` (None: it
    does)."""
    eq = m.eq_type
    checks = [
        (m.opt.integrator != int(mujoco.mjtIntegrator.mjINT_EULER), "integrator is not Euler"),
        (m.nsensor > 0, "model has sensors"),
        (m.nu > 0, "model has actuators"),
        (m.njnt == 0 or np.any(m.jnt_type != _SLIDE), "not every joint is a slide"),
        (m.ntendon > 0 and not two_site_slide_tendons(m), "a tendon is not a two-site segment"),
        (np.any(m.tendon_stiffness) or np.any(m.tendon_damping) or np.any(m.tendon_armature)
         or np.any(m.tendon_frictionloss) or np.any(m.tendon_limited),
         "tendon springs, dampers, armature, friction or limits"),
        (np.any(m.jnt_stiffness) or np.any(m.jnt_limited) or np.any(m.dof_frictionloss),
         "joint springs, limits or dof friction"),
        (np.any(m.body_gravcomp) or np.any(m.opt.wind) or m.opt.density or m.opt.viscosity,
         "gravity compensation or fluid forces"),
        (np.any((eq != _EQ.mjEQ_CONNECT) & (eq != _EQ.mjEQ_TENDON)),
         "equality other than connect / tendon"),
        (np.any((eq == _EQ.mjEQ_TENDON) & (m.eq_obj2id >= 0)), "two-tendon equality"),
        (np.any(m.geom_condim != 1), "contacts with friction (condim > 1)"),
        (np.any(m.pair_dim != 1) if m.npair else False, "explicit contact pair with friction"),
    ]
    for bad, why in checks:
        if bad:
            return why
    if tables is None:
        return "a body has more than three dofs on its chain"
    return None


def _row_entries(dofs, axes, b_plus, b_minus, u):
    """Rows ``u . (J(b_plus) - J(b_minus))`` for body ids ``(R,)`` and directions ``u (R, 3)``:
    ``cols (R, 6)`` (numpy when ``dofs`` and the ids are numpy) and ``vals (R, 6)``."""
    ax = jnp.asarray(axes, u.dtype)
    xp = np if isinstance(dofs, np.ndarray) else jnp
    cols = xp.concatenate([dofs[b_plus], dofs[b_minus]], axis=-1)
    vals = jnp.concatenate([jnp.einsum("rdk,rk->rd", ax[b_plus], u),
                            -jnp.einsum("rdk,rk->rd", ax[b_minus], u)], axis=-1)
    return cols, vals


def _static_rows(dofs, ndof, axes, b_plus, b_minus, u):
    """:func:`_row_entries` for CONSTANT body ids (numpy), plus ``real (R, 6)``: the entries of
    a body's actual dofs (the others are padding, always 0)."""
    cols, vals = _row_entries(dofs, axes, b_plus, b_minus, u)
    w = np.arange(_DOFS)
    real = np.concatenate([w < ndof[b_plus][:, None], w < ndof[b_minus][:, None]], axis=-1)
    return vals, cols, real


def _dense_rows(dofs, axes, b_plus, b_minus, u, nv):
    """The same rows for body ids known only at run time, as a dense ``(R, nv)`` block."""
    cols, vals = _row_entries(jnp.asarray(dofs), axes, b_plus, b_minus, u)
    rows = jnp.arange(u.shape[0])[:, None]
    return jnp.zeros((u.shape[0], nv), u.dtype).at[rows, cols].add(vals)


def _constraint_fn(m: mujoco.MjModel, tables) -> Callable:
    """``make_constraint`` with row-sparse Jacobians: MJX's rows (connect, tendon equality,
    frictionless contacts, in MJX's order) and MJX's impedance / reference formulas."""
    dofs_np, axes_np = tables
    ndof_np = np.count_nonzero(np.any(axes_np != 0, axis=-1), axis=-1)  # dofs per body
    nv = m.nv
    eq_on = not (m.opt.disableflags & (_DSBL.mjDSBL_EQUALITY | _DSBL.mjDSBL_CONSTRAINT))
    con_id = np.nonzero(m.eq_type == _EQ.mjEQ_CONNECT)[0] if eq_on else np.zeros(0, int)
    ten_id = np.nonzero(m.eq_type == _EQ.mjEQ_TENDON)[0] if eq_on else np.zeros(0, int)
    # connect: bodies (sites resolved to their bodies) and anchors
    is_site = m.eq_objtype[con_id] == int(mujoco.mjtObj.mjOBJ_SITE)
    b1, b2 = m.eq_obj1id[con_id].copy(), m.eq_obj2id[con_id].copy()
    b1[is_site] = m.site_bodyid[b1[is_site]]
    b2[is_site] = m.site_bodyid[b2[is_site]]
    # tendons: each one's two sites and bodies; tendon equality rows use those of ``t``
    s0, s1 = m.wrap_objid[m.tendon_adr], m.wrap_objid[m.tendon_adr + 1]
    t = m.eq_obj1id[ten_id]
    tb0, tb1 = m.site_bodyid[s0[t]], m.site_bodyid[s1[t]]
    same = tb0 == tb1

    def make(mx: mjx.Model, d: mjx.Data) -> mjx.Data:
        if m.opt.disableflags & _DSBL.mjDSBL_CONSTRAINT:
            return constraint.make_constraint(mx, d)
        dt = d.qpos.dtype
        parts = []  # per row group: (pos_aref, pos_imp, invweight, solref, solimp, margin)
        static = []  # (vals, cols, real) of the equality rows
        contact = jnp.zeros((0, nv), dt)

        if con_id.size:
            n = con_id.size
            data = mx.eq_data[con_id].astype(dt)  # from mx: a per-environment size scales it
            p1 = jnp.einsum("nij,nj->ni", d.xmat[b1], data[:, 0:3]) + d.xpos[b1]
            p2 = jnp.einsum("nij,nj->ni", d.xmat[b2], data[:, 3:6]) + d.xpos[b2]
            if m.nsite:
                p1 = jnp.where(is_site[:, None], d.site_xpos[m.eq_obj1id[con_id]], p1)
                p2 = jnp.where(is_site[:, None], d.site_xpos[m.eq_obj2id[con_id]], p2)
            pos = p1 - p2  # (n, 3): one row per axis
            active = d.eq_active[con_id].astype(dt)
            rep = lambda x: jnp.repeat(jnp.asarray(x, dt), 3, axis=0)  # noqa: E731
            axis_rows = jnp.tile(jnp.eye(3, dtype=dt), (n, 1))
            vals, cols, real = _static_rows(dofs_np, ndof_np, axes_np, np.repeat(b1, 3),
                                            np.repeat(b2, 3), axis_rows)
            act = jnp.repeat(active, 3)
            inv = m.body_invweight0[b1, 0] + m.body_invweight0[b2, 0]
            static.append((vals * act[:, None], cols, real))
            parts.append((pos.reshape(-1) * act,
                          jnp.repeat(jnp.linalg.norm(pos, axis=-1), 3) * act, rep(inv) * act,
                          rep(m.eq_solref[con_id]) * act[:, None],
                          rep(m.eq_solimp[con_id]) * act[:, None], jnp.zeros(3 * n, dt)))

        if m.ntendon:
            dif = d.site_xpos[s1] - d.site_xpos[s0]
            d = d.replace(ten_length=jnp.linalg.norm(dif, axis=-1))
        if ten_id.size:
            dif, length = dif[t], d.ten_length[t]
            unit = jnp.where((length < mujoco.mjMINVAL)[:, None], jnp.array([1.0, 0.0, 0.0], dt),
                             dif / jnp.maximum(length, mujoco.mjMINVAL)[:, None])
            unit = jnp.where(same[:, None], 0.0, unit)  # as mjx: no moment within one body
            vals, cols, real = _static_rows(dofs_np, ndof_np, axes_np, tb1, tb0, unit)
            active = d.eq_active[ten_id].astype(dt)
            pos = (length - mx.tendon_length0[t].astype(dt) - mx.eq_data[ten_id, 0].astype(dt)) \
                * active  # rest lengths from mx (batched per environment when sizes vary)
            static.append((vals * active[:, None], cols, real & ~same[:, None]))
            parts.append((pos, pos,
                          jnp.asarray(m.tendon_invweight0[t], dt) * active,
                          jnp.asarray(m.eq_solref[ten_id], dt) * active[:, None],
                          jnp.asarray(m.eq_solimp[ten_id], dt) * active[:, None],
                          jnp.zeros(ten_id.size, dt)))

        cid = np.nonzero(d._impl.contact.dim == 1)[0]
        if cid.size:
            c = jax.tree.map(lambda x: x[cid], d._impl.contact)
            dist = c.dist - c.includemargin
            active = (dist < 0).astype(dt)
            gb = jnp.asarray(m.geom_bodyid)[c.geom]  # (ncon, 2)
            contact = _dense_rows(dofs_np, axes_np, gb[:, 1], gb[:, 0], c.frame[:, 0, :], nv)
            inv = jnp.asarray(m.body_invweight0[:, 0], dt)
            contact = contact * active[:, None]
            parts.append((dist * active, dist,
                          inv[gb[:, 0]] + inv[gb[:, 1]], c.solref, c.solimp, c.includemargin))

        if not parts:
            return constraint.make_constraint(mx, d)  # no rows: MJX's empty layout
        static = static or [(jnp.zeros((0, 2 * _DOFS), dt), np.zeros((0, 2 * _DOFS), int),
                             np.zeros((0, 2 * _DOFS), bool))]
        sparse = RowSparse.build(jnp.concatenate([x[0] for x in static]),
                                 np.concatenate([x[1] for x in static]), nv,
                                 np.concatenate([x[2] for x in static]))
        J = ConstraintJacobian(sparse=sparse, contact=contact)
        pos_aref, pos_imp, invw, solref, solimp, margin = (
            jnp.concatenate([p[i] for p in parts]) for i in range(6))
        if J.shape[0] != d._impl.nefc:
            raise AssertionError(f"row-sparse constraints: {J.shape[0]} rows, MJX expects "
                                 f"{d._impl.nefc}")
        k, b, imp = jax.vmap(lambda sr, si, p: constraint._kbi(mx, sr, si, p))(
            solref, solimp, pos_imp)
        r = jnp.maximum(invw * (1 - imp) / imp, mujoco.mjMINVAL)
        aref = -b * (J @ d.qvel) - k * imp * pos_aref
        if m.opt.solver == int(mujoco.mjtSolver.mjSOL_NEWTON):
            J = J.dense()  # MJX's Newton step forms J^T D J
        return d.tree_replace({"_impl.efc_J": J, "_impl.efc_D": 1 / r, "_impl.efc_aref": aref,
                               "_impl.efc_pos": pos_aref + margin, "_impl.efc_margin": margin,
                               "_impl.efc_frictionloss": jnp.zeros_like(aref)})

    return make


def make_step(m: mujoco.MjModel) -> Callable[[mjx.Model, mjx.Data], mjx.Data]:
    """``step(mx, d) -> d`` equal to ``mjx.step`` for ``m`` up to float32 summation order, with
    row-sparse constraint Jacobians (module docstring); ``mjx.step`` itself for models outside
    the supported set (:func:`unsupported_reason` says why)."""
    tables = _body_tables(m)
    if _unsupported(m, tables) is not None:
        return mjx.step
    make_constraint = _constraint_fn(m, tables)
    damper = not m.opt.disableflags & _DSBL.mjDSBL_DAMPER

    def step(mx: mjx.Model, d: mjx.Data) -> mjx.Data:
        efc_j_in = d._impl.efc_J
        d = smooth.kinematics(mx, d)
        d = smooth.com_pos(mx, d)
        d = smooth.camlight(mx, d)
        d = smooth.crb(mx, d)
        d = smooth.factor_m(mx, d)
        d = collision_driver.collision(mx, d)
        d = make_constraint(mx, d)  # also sets ten_length
        d = smooth.com_vel(mx, d)
        # passive: only dof damping is non-zero in the supported set
        qfrc_passive = -mx.dof_damping * d.qvel if damper else jnp.zeros_like(d.qvel)
        d = d.replace(qfrc_passive=qfrc_passive, qfrc_gravcomp=jnp.zeros_like(d.qvel))
        d = smooth.rne(mx, d)
        d = forward.fwd_actuation(mx, d)
        qfrc_smooth = d.qfrc_passive - d.qfrc_bias + d.qfrc_actuator + d.qfrc_applied
        d = d.replace(qfrc_smooth=qfrc_smooth, qacc_smooth=smooth.solve_m(mx, d, qfrc_smooth))
        if d._impl.nefc == 0:
            d = d.replace(qacc=d.qacc_smooth)
        else:
            d = solver.solve(mx, d)
        d = d.tree_replace({"_impl.efc_J": efc_j_in})  # keep the Data layout for lax.scan
        return forward.euler(mx, d)

    return jax.named_call(step, name="diffdef_mjx_step")


def unsupported_reason(m: mujoco.MjModel) -> str | None:
    """Why :func:`make_step` falls back to ``mjx.step`` for ``m`` (None: it does not)."""
    return _unsupported(m, _body_tables(m))
