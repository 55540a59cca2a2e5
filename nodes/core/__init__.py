"""Core control node: sliding-mode observer, SMC, CA, adaptive SMC and LQR (Yuan et al. 2021).

The method of ``paper/yuan2021-vce-ftc.md`` as ``paper/ERRATA.md`` corrects it. Modules:

- :mod:`nodes.core.params`: ``[controller]`` of config/rig.toml (:class:`ControllerParams`).
- :mod:`nodes.core.design`: offline design with condition checks (:class:`rig.errors.DesignError`
  says which fails): the observer's canonical form T (eq. 5), P2 (eq. 9), G_l and G_n (eq. 12),
  the SMC matrices (eqs. 19-22), the allocations (eqs. 32-35, ERRATA 5), eq. 27, LQR.
- :mod:`nodes.core.observer`: :class:`SlidingModeObserver` (eqs. 6, 7, 14) with the
  effectiveness reconstruction of eq. 15 (sign corrected, excitation-gated, held and flagged),
  implicit in its stiff channel so it is stable at the core's 2 ms.
- :mod:`nodes.core.laws`: :class:`Allocation` and the laws ``lqr``, ``smc``, ``ca``, ``asmc``.
- :mod:`nodes.core.controller`: :class:`Controller`, the object the core node runs.
- :mod:`nodes.core.sim`, :mod:`nodes.core.figures`: the paper's Section 3 offline (``rig sim``).

Controller API (for nodes/core/node.py)
---------------------------------------
Units: normalised deviations from the design point, one unit = ``params.norm_unit_pct`` %
(18.5 %) of the design value, for inputs and outputs alike. Orders: ``y = [nh, pi_t]``
(``params.outputs``), ``u = [wf, a8, a125]`` (``params.inputs``), ``r`` like y.

``ctrl = Controller.from_params(cfg.controller)``
    Designs everything; raises DesignError (a RigError) naming a failing condition.
``ctrl.reset(y, r=None, u_now=None)``
    Start: observer at x-hat = y, the law's integrator set so that the first command equals
    ``u_now`` (default zeros; pass the actuators' present deviation for a bumpless start).
``u = ctrl.update(dt, y, r)``
    One period (dt in seconds; 0.002 at 500 Hz). Measurements may be held between their
    100 Hz updates. Order inside: observer step with the previous command (A8 effectiveness
    from the measured pi_t, Wf and A125 as known inputs), F-hat (if its source is the
    observer), law, bumpless offset, ``u_limit``, integrator/adaptation. Returns a new list of
    ``m`` floats. Never raises: non-finite input holds the last command (``bad_inputs``).
``ctrl.set_law(name)``
    ``"lqr" | "smc" | "ca" | "asmc"``, bumpless from the last command.
``ctrl.set_fhat(diag)`` / ``ctrl.set_fhat(0.4, actuator="a8")`` / ``ctrl.set_fhat(None)``
    A fixed F-hat diagonal, one fixed entry, or "take it from the observer". Bumpless.
``ctrl.set_allocation(name)``
    ``"eq34" | "min_effort"``, bumpless.
``ctrl.status()``
    dict: ``law``, ``allocation``, ``s`` (switching function, eq. 19), ``v`` (virtual control
    B F-hat u), ``rho``, ``u``, ``fhat`` (in use; adaptive for asmc), ``fhat_source``,
    ``fhat_fixed``, ``fhat_observer`` ({"a8": estimate}), ``fhat_held`` (observer estimate
    held: too little excitation or not sliding), ``observer_sliding``, ``e_y``,
    ``inside_eq27`` (eta0 below the eq. 27 bound for the F-hat in use), ``eq27_bound``,
    ``norm_fhat_inv_bstar``, ``eta0_clipped``, ``saturated``, ``bumpless_active``,
    ``bad_inputs``.
``ctrl.eq27(f_true=None)``, ``ctrl.start_report``
    Theorem 2's condition; every start, switch and F-hat change logs a one-line report on the
    ``nodes.core`` logger and keeps it in ``start_report``.

The ``set_*`` calls raise a RigError (UsageError or DesignError) and leave the controller as it
was when the value is refused, so a node can answer a bad operator command and go on.

Cost: one ``update`` is plain Python on 2 x 2 / 2 x 3 tuples; ``python -m nodes.core.bench``
measures a median of 9-45 us per call (depending on law, allocation and F-hat source) on the
shared 2-core development machine; nothing allocates numpy arrays per step except an observer
with more than one measured output. A jittery ``dt`` is fine (the A8 observer discretises in
closed form).

Notes for the node: sensor data arriving at 100 Hz and held over five 2 ms periods are fine
with the default boundary layer (epsilon = 0.02; ERRATA 9's 0.01 limit-cycles then). With an
observer-fed F-hat and a locked actuator, prefer ``allocation = "min_effort"``: eq34 divides by
F-hat and drives the locked actuator's command towards 1 / fhat_min times its share.
"""

__all__ = ["Controller", "ControllerParams"]


def __getattr__(name: str):
    # Lazy, so that loading config/rig.toml (which imports nodes.core.params) does not pull in
    # scipy and the design code in every process of the rig.
    if name == "Controller":
        from nodes.core.controller import Controller

        return Controller
    if name == "ControllerParams":
        from nodes.core.params import ControllerParams

        return ControllerParams
    raise AttributeError(f"module 'nodes.core' has no attribute {name!r}")
