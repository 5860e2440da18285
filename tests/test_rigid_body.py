"""The compiled rigid-body terms (shared/rigid_body.py) against Pinocchio, the reference: every
term at random states of every built-in robot, of a chain with every supported joint kind and of
Pinocchio's sample manipulator, with gravity."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

from teleop_lab.shared import rigid_body, robots

RNG = np.random.default_rng(7)


def _mixed_chain() -> tuple[pin.Model, int]:
    """Revolute about an oblique axis, prismatic along x, revolute about y, prismatic along an oblique
    axis, revolute about x: every joint kind the compiled terms take, at random placements."""
    model, parent = pin.Model(), 0
    joints = [pin.JointModelRevoluteUnaligned(np.array([0.3, 0.5, 0.8]) / np.linalg.norm([0.3, 0.5, 0.8])),
              pin.JointModelPX(), pin.JointModelRY(), pin.JointModelPrismaticUnaligned(np.array([0.0, 0.6, 0.8])),
              pin.JointModelRX()]
    pin.seed(3)
    for k, joint in enumerate(joints):
        parent = model.addJoint(parent, joint, pin.SE3.Random(), f"j{k}")
        model.appendBodyToJoint(parent, pin.Inertia.Random(), pin.SE3.Identity())
    model.armature = RNG.uniform(0.0, 0.1, model.nv)
    frame = model.addFrame(pin.Frame("ee", parent, 0, pin.SE3.Random(), pin.OP_FRAME))
    return model, frame


def _sample_manipulator() -> tuple[pin.Model, int]:
    model = pin.buildSampleModelManipulator()
    model.armature = np.full(model.nv, 0.01)
    frame = model.addFrame(pin.Frame("ee", model.njoints - 1, 0, pin.SE3.Random(), pin.OP_FRAME))
    return model, frame


def _cases() -> list[tuple[str, pin.Model, int, str]]:
    out = [(r.name, r.model, r.ee_frame, r.task) for r in
           (robots.one_dof(), robots.planar_2dof(), robots.scaled(robots.planar_2dof(), 1.3))]
    out.append(("mixed chain", *_mixed_chain(), "cartesian"))
    out.append(("sample manipulator", *_sample_manipulator(), "cartesian"))
    out.append(("sample manipulator, planar task", *_sample_manipulator(), "planar"))
    return out


def _pinocchio_terms(model: pin.Model, frame: int, task: str, q: np.ndarray, dq: np.ndarray
                     ) -> tuple[np.ndarray, ...]:
    data = model.createData()
    pin.computeAllTerms(model, data, q, dq)
    M = np.triu(data.M) + np.triu(data.M, 1).T
    if task == "joint":
        return M, data.nle.copy(), data.g.copy(), q.copy(), np.eye(model.nv)
    m = 2 if task == "planar" else 3
    J = pin.getFrameJacobian(model, data, frame, pin.LOCAL_WORLD_ALIGNED)[:m]
    x = pin.updateFramePlacement(model, data, frame).translation[:m]
    return M, data.nle.copy(), data.g.copy(), x.copy(), J.copy()


@pytest.mark.parametrize(("name", "model", "frame", "task"), _cases(), ids=[c[0] for c in _cases()])
def test_terms_equal_pinocchios(name: str, model: pin.Model, frame: int, task: str) -> None:
    chain = rigid_body.pack(model, frame, task)
    for _ in range(40):
        q, dq = RNG.uniform(-3.0, 3.0, model.nv), RNG.uniform(-5.0, 5.0, model.nv)
        got = rigid_body.terms(chain, q, dq)
        want = _pinocchio_terms(model, frame, task, q, dq)
        for label, a, b in zip(("M", "nle", "g", "x", "J"), got, want, strict=True):
            scale = max(1.0, float(np.max(np.abs(b))))
            np.testing.assert_allclose(a, b, rtol=0, atol=1e-12 * scale, err_msg=f"{name}: {label}")
        # An identity: the kinetic energy ½ q̇ᵀ M q̇ is the links' (Pinocchio sums them without
        # forming M) plus the rotors' ½ Σ I_a q̇² (added here: Pinocchio 4.1's energy and its crba
        # disagree on the rotors of unaligned joints).
        links = model.copy()
        links.armature = np.zeros(model.nv)
        kinetic = pin.computeKineticEnergy(links, links.createData(), q, dq) + 0.5 * np.sum(model.armature * dq * dq)
        assert 0.5 * dq @ got[0] @ dq == pytest.approx(kinetic, rel=1e-12, abs=1e-14)


def test_state_pass_unpacks_to_the_terms_and_the_task_velocity() -> None:
    r = robots.planar_2dof()
    q, dq = np.array([0.3, -0.7]), np.array([1.1, -0.4])
    M, nle, g, x, dx, J = rigid_body.unpack(rigid_body.state_pass(r.chain, q, dq), r.n, r.task_dim)
    for a, b in zip((M, nle, g, x, J), rigid_body.terms(r.chain, q, dq), strict=True):
        assert np.array_equal(a, b)
    np.testing.assert_allclose(dx, J @ dq, rtol=1e-15)
    P = rigid_body.state_pass(r.chain, q, dq)
    at_x, at_dx = rigid_body.pass_slices(r.n, r.task_dim)
    assert len(P) == rigid_body.pass_size(r.n, r.task_dim)
    assert np.array_equal(P[at_x], x) and np.array_equal(P[at_dx], dx)


def test_a_joint_of_another_kind_is_refused_by_name() -> None:
    model = pin.Model()
    joint = model.addJoint(0, pin.JointModelSphericalZYX(), pin.SE3.Identity(), "shoulder")
    model.appendBodyToJoint(joint, pin.Inertia.Random(), pin.SE3.Identity())
    frame = model.addFrame(pin.Frame("ee", joint, 0, pin.SE3.Identity(), pin.OP_FRAME))
    with pytest.raises(ValueError, match="'shoulder'.*only revolute and prismatic"):
        rigid_body.pack(model, frame, "cartesian")
