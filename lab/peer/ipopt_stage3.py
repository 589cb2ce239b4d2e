#!/usr/bin/env python3
"""The peer baseline of stage 3: the same discretised race in CasADi, solved by IPOPT.

Reads the problem `flightd bench plan --stage full --peer ipopt` writes (planner_worker::
full::peer::PeerProblem: the nodes, rows and warm start of our stage 3, physical units),
builds the same NLP -- RK4 multiple shooting with `substeps` steps per interval and the
quaternion renormalised after them, one time-step scale per segment, the gates at the nodes
that end the segments, the limits at every node and half-way between -- starts IPOPT (MUMPS)
from the same warm start, and prints one JSON object: the lap, IPOPT's status, iterations
and seconds (building the problem, and solving it).

    python3 lab/peer/ipopt_stage3.py PROBLEM.json [--tol 1e-6] [--max-iter 3000]

Needs PyPI `casadi` (IPOPT and MUMPS come with it).
"""

import argparse
import json
import sys
import time

try:
    import casadi as ca
except ImportError:
    print(json.dumps({"error": "casadi is not installed (pip install casadi)"}))
    sys.exit(2)


def rotation(q):
    w, x, y, z = q[0], q[1], q[2], q[3]
    v = ca.vertcat(x, y, z)
    skew = ca.vertcat(
        ca.horzcat(0, -z, y), ca.horzcat(z, 0, -x), ca.horzcat(-y, x, 0)
    )
    return (w * w - ca.dot(v, v)) * ca.DM.eye(3) + 2 * (v @ v.T) + 2 * w * skew


def dynamics(veh):
    """x' = f(x, u) of model::dynamics (eq. 3): p, q, v, w, f; u = thrust rates."""
    x = ca.SX.sym("x", 17)
    u = ca.SX.sym("u", 4)
    q, v, w, f = x[3:7], x[7:10], x[10:13], x[13:17]
    r = rotation(q)
    alloc = ca.DM(veh["torque_allocation"])
    inertia = ca.DM(veh["inertia"])
    drag = ca.diag(ca.DM(veh["drag"]))
    thrust = ca.sum1(f)
    acc = (
        r[:, 2] * (thrust / veh["mass"])
        + ca.DM([0, 0, -veh["gravity"]])
        - r @ drag @ r.T @ v
    )
    jw = inertia * w
    wdot = (alloc @ f - ca.cross(w, jw)) / inertia
    qdot = 0.5 * ca.vertcat(
        -q[1] * w[0] - q[2] * w[1] - q[3] * w[2],
        q[0] * w[0] + q[2] * w[2] - q[3] * w[1],
        q[0] * w[1] - q[1] * w[2] + q[3] * w[0],
        q[0] * w[2] + q[1] * w[1] - q[2] * w[0],
    )
    return ca.Function("f", [x, u], [ca.vertcat(v, qdot, acc, wdot, u)])


def rk4(f, substeps, normalise):
    x = ca.SX.sym("x", 17)
    u = ca.SX.sym("u", 4)
    h = ca.SX.sym("h")
    dt = h / substeps
    y = x
    for _ in range(substeps):
        k1 = f(y, u)
        k2 = f(y + 0.5 * dt * k1, u)
        k3 = f(y + 0.5 * dt * k2, u)
        k4 = f(y + dt * k3, u)
        y = y + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    if normalise:
        q = y[3:7] / ca.norm_2(y[3:7])
        y = ca.vertcat(y[0:3], q, y[7:17])
    return ca.Function("step", [x, u, h], [y])


def build(p, tol, max_iter, print_level=0):
    veh = p["vehicle"]
    nodes, h_ref = p["nodes"], p["h_ref"]
    n = sum(nodes)
    segment = [s for s, count in enumerate(nodes) for _ in range(count)]
    f = dynamics(veh)
    step = rk4(f, p["substeps"], True)
    half = rk4(f, 1, False)
    opti = ca.Opti()
    # The scaling of our stage 3: speeds and rates / 10, thrusts / f_max, rates / fdot_max.
    scale = ca.DM([1] * 7 + [10] * 6 + [veh["thrust_max"]] * 4)
    xs = opti.variable(17, n + 1)
    us = opti.variable(4, n)
    eta = opti.variable(len(nodes))
    x = ca.diag(scale) @ xs
    u = veh["thrust_rate_max"] * us
    w_max = [b * (1 - p["rate_margin"]) for b in veh["body_rate_max"]]
    cost = 0
    opti.subject_to(x[:, 0] == ca.DM(p["start"]))
    end = 0
    for s, count in enumerate(nodes):
        end += count
        if s < len(p["gates"]):
            g = p["gates"][s]
            pos = x[0:3, end]
            for a in g["planes"]:
                opti.subject_to(ca.dot(ca.DM(a[:3]), pos) == a[3])
            for a in g["sides"]:
                opti.subject_to(ca.dot(ca.DM(a[:3]), pos) <= a[3])
            if g["ball"] is not None:
                c = ca.DM(g["ball"][:3])
                opti.subject_to(ca.sumsqr(pos - c) <= g["ball"][3] ** 2)
    for k in range(n):
        h = h_ref[segment[k]] * eta[segment[k]]
        opti.subject_to(x[:, k + 1] == step(x[:, k], u[:, k], h))
        mid = half(x[:, k], u[:, k], 0.5 * h)
        opti.subject_to(opti.bounded(-ca.DM(w_max), mid[10:13], ca.DM(w_max)))
        opti.subject_to(opti.bounded(-1, us[:, k], 1))
        cost += h * (1 + p["input_weight"] * ca.sumsqr(us[:, k]))
    # Node 0's state is given: no bounds on it (as ours).
    for k in range(1, n + 1):
        opti.subject_to(
            opti.bounded(veh["thrust_min"], x[13:17, k], veh["thrust_max"])
        )
        opti.subject_to(opti.bounded(-ca.DM(w_max), x[10:13, k], ca.DM(w_max)))
        if k < n:
            opti.subject_to(x[2, k] >= p["min_height"])
    opti.subject_to(opti.bounded(p["eta_min"], eta, p["eta_max"]))
    opti.subject_to(x[0:3, n] == ca.DM(p["end_position"]))
    opti.subject_to(x[7:10, n] == ca.DM(p["end_velocity"]))
    opti.subject_to(x[10:13, n] == 0)
    opti.minimize(cost)
    # The warm start of our stage 3 (eta = 1).
    opti.set_initial(xs, ca.DM(p["initial_states"]).T / ca.repmat(scale, 1, n + 1))
    opti.set_initial(us, ca.DM(p["initial_inputs"]).T / veh["thrust_rate_max"])
    opti.set_initial(eta, 1)
    opti.solver(
        "ipopt",
        # expand: the MX graph as one SX function, CasADi's fast path (what a tuned peer
        # formulation uses; without it IPOPT's evaluations dominate).
        {"print_time": False, "expand": True},
        {
            "tol": tol,
            "max_iter": max_iter,
            "print_level": print_level,
            "linear_solver": "mumps",
            "sb": "yes",
        },
    )
    lap = sum(count * h * eta[s] for s, (count, h) in enumerate(zip(nodes, h_ref)))
    return opti, lap, n


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("problem")
    ap.add_argument("--tol", type=float, default=1e-6)
    ap.add_argument("--max-iter", type=int, default=3000)
    ap.add_argument("--print-level", type=int, default=0, help="IPOPT's (5: per iteration)")
    args = ap.parse_args()
    with open(args.problem) as fh:
        p = json.load(fh)
    began = time.perf_counter()
    opti, lap, n = build(p, args.tol, args.max_iter, args.print_level)
    built = time.perf_counter()
    try:
        sol = opti.solve()
        solved = True
    except RuntimeError:
        sol = opti.debug
        solved = False
    done = time.perf_counter()
    stats = opti.stats()
    print(
        json.dumps(
            {
                "solver": "ipopt " + ca.__version__,
                "intervals": n,
                "solved": solved,
                "status": stats.get("return_status"),
                "iterations": stats.get("iter_count"),
                "lap_s": float(sol.value(lap)),
                "build_s": built - began,
                # IPOPT's own wall time (its iterations and our functions' evaluations)...
                "solve_s": stats.get("t_wall_total", done - built),
                # ... and all of opti.solve(), with CasADi's set-up of the solver.
                "setup_and_solve_s": done - built,
            }
        )
    )


if __name__ == "__main__":
    main()
