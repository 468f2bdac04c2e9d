#!/usr/bin/env python3
"""Checks a CALVIN installation end to end for robouniview (docs/calvin.md): the harness's
packages import, calvin_env is a git checkout, the environment builds (from a dataset's
validation folder, or from calvin_env's own configurations), resets to the harness's first
chain, renders both cameras at the sizes the model takes, steps through `RoboUniViewModel` with
the task oracle checking every step; then (with --evaluate) one short chain through
`robouniview.calvin.evaluate` in a worker process.

    python scripts/check-calvin.py                                  # calvin_env's configs, EGL
    python scripts/check-calvin.py --dataset dataset/task_ABC_D     # make_env's way
    python scripts/check-calvin.py --no-egl --steps 5 --evaluate    # TinyRenderer (CPU)

Exit status 0 when every check passed; each failure says what is missing.
"""

import argparse
import pathlib
import sys
import time
import traceback

REPO = pathlib.Path(__file__).resolve().parents[1]


def check(what, fn):
    t = time.perf_counter()
    try:
        out = fn()
    except Exception as e:  # noqa: BLE001: report and go on
        print(f"FAIL {what}: {type(e).__name__}: {e}")
        if not isinstance(e, ImportError):
            traceback.print_exc(limit=3)
        return False, None
    print(f"ok   {what} ({time.perf_counter() - t:.1f} s){': ' + str(out) if out not in (None, True) else ''}")
    return True, out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", help="a CALVIN dataset folder (make_env reads validation/.hydra/merged_config.yaml)")
    ap.add_argument("--scene", default="calvin_scene_D", help="without --dataset: calvin_env's scene configuration")
    ap.add_argument("--no-egl", action="store_true", help="PyBullet's TinyRenderer (CPU) instead of the EGL plugin")
    ap.add_argument("--weights", default=str(REPO / "tests/fixtures/policy_tiny.safetensors"))
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--evaluate", action="store_true", help="also one chain of --steps steps through robouniview.calvin.evaluate")
    args = ap.parse_args()
    results = []

    def imp(name):
        return lambda: getattr(__import__(name), "__file__", name)

    for name in ["robouniview", "pybullet", "hydra", "omegaconf", "calvin_env", "calvin_agent", "pyhash"]:
        results.append(check(f"import {name}", imp(name))[0])
    if not all(results):
        print("install what failed (docs/calvin.md, 'Installing CALVIN') and run again")
        return 1

    def git_checkout():
        import calvin_env
        from calvin_env.utils.utils import get_git_commit_hash

        return get_git_commit_hash(pathlib.Path(calvin_env.__file__))

    results.append(check("calvin_env is a git checkout (calvin_env's env asks git for its commit)", git_checkout)[0])

    from robouniview.calvin import RoboUniViewModel, find_cameras
    from robouniview.calvin.evaluate import CalvinEnvFactory, CalvinHarness, run_chain

    ok, harness = check("CALVIN's harness pieces (get_sequences, the task oracle, the annotations)", CalvinHarness)
    results.append(ok)

    def load_policy():
        import robouniview

        return robouniview.Policy(args.weights)

    # The policy before the environment: in one process, PyBullet's EGL plugin loaded first and the
    # policy's GPU device opened after it crashed the next render (docs/calvin.md, "Loading order").
    ok, policy = check(f"the policy ({args.weights}), loaded before the environment", load_policy)
    results.append(ok)
    factory = CalvinEnvFactory(args.dataset, scene=args.scene, use_egl=False if args.no_egl else None)
    ok, env = check(f"the environment ({'make_env: ' + args.dataset if args.dataset else 'calvin_env configs: ' + args.scene})", factory)
    results.append(ok)
    if not (harness and env and policy):
        return 1

    def first_chain():
        state, seq = harness.sequences(1)[0]
        robot_obs, scene_obs = harness.initial_env_state(state)
        obs = env.reset(robot_obs=robot_obs, scene_obs=scene_obs)
        s, g = obs["rgb_obs"]["rgb_static"], obs["rgb_obs"]["rgb_gripper"]
        assert s.shape == (200, 200, 3) and g.shape == (84, 84, 3), f"camera images {s.shape}, {g.shape}: expected 200x200 and 84x84"
        assert obs["robot_obs"].shape == (15,), f"robot_obs {obs['robot_obs'].shape}"
        static, gripper = find_cameras(env)
        return f"{seq}; cameras {static.name} fov {static.fov}, {gripper.name} fov {gripper.fov}"

    results.append(check("reset to the harness's first chain, both cameras rendered", first_chain)[0])

    def steps():
        model = RoboUniViewModel(policy, env)
        state, seq = harness.sequences(1)[0]
        r = run_chain(env, model, harness, {"chain": 0, "initial_state": state, "sequence": list(seq)}, ep_len=args.steps)
        if "error" in r:
            raise RuntimeError(r["error"] + "\n" + r.get("traceback", ""))
        t = r["timing"]
        return f"{t['steps']} steps, env {t['env_s'] / t['steps'] * 1e3:.1f} ms a step, first subtask {r['subtasks'][0]}"

    results.append(check(f"{args.steps} steps through RoboUniViewModel with the oracle ({args.weights})", steps)[0])

    if args.evaluate:

        def one_chain():
            from robouniview.calvin.evaluate import evaluate

            s = evaluate(policy=policy, env_factory=factory, num_sequences=1, ep_len=args.steps, workers=1, progress=False)
            if s.errors:
                raise RuntimeError(s.errors[0]["error"])
            return s.table().splitlines()[-1]

        results.append(check("one chain through robouniview.calvin.evaluate (a worker process)", one_chain)[0])
    print("all checks passed" if all(results) else "some checks failed")
    return 0 if all(results) else 1


if __name__ == "__main__":
    sys.exit(main())
