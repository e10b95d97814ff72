"""highway-v0 with tailq traffic beside the same scene with highway-env's IDMVehicles: steps/s.

    python examples/highway_env_traffic.py <run_dir> [--level 0.5] [--vehicles 20] [--steps 200]
"""

from __future__ import annotations

import argparse
import statistics
import time

import gymnasium as gym
import highway_env  # noqa: F401  (registers highway-v0)
import torch

import tailq.highway

TYPES = {"tailq": "tailq.highway.TailqVehicle", "IDM": "highway_env.vehicle.behavior.IDMVehicle"}


def steps_per_second(vehicle_type: str, vehicles: int, steps: int, seed: int = 0) -> float:
    """Env steps/s of ``highway-v0`` with ``vehicles`` others of ``vehicle_type``, one
    simulation frame per step (15 Hz), the ego idling; a crash ends the episode early."""
    env = gym.make("highway-v0")
    env.unwrapped.config.update({"other_vehicles_type": vehicle_type,
                                 "vehicles_count": vehicles, "policy_frequency": 15,
                                 "duration": steps})
    env.reset(seed=seed)
    done, start = 0, time.perf_counter()
    while done < steps:
        *_, terminated, truncated, _ = env.step(1)  # IDLE
        done += 1
        if terminated or truncated:
            break
    rate = done / (time.perf_counter() - start)
    env.close()
    return rate


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("run_dir")
    parser.add_argument("--level", type=float, default=0.5)
    parser.add_argument("--vehicles", type=int, default=20)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args()
    torch.set_num_threads(1)  # one call of ~20 rows per frame: more threads only contend
    tailq.highway.configure(args.run_dir, level=args.level)
    rates = {name: [] for name in TYPES}
    for k in range(args.repeats):  # interleaved, so both scenes see the same machine load
        for name, path in TYPES.items():
            rates[name].append(steps_per_second(path, args.vehicles, args.steps, seed=k))
    median = {name: statistics.median(r) for name, r in rates.items()}
    for name in TYPES:
        print(f"{args.vehicles} {name} vehicles: {median[name]:.1f} steps/s")
    print(f"tailq / IDM: {median['tailq'] / median['IDM']:.2f}")


if __name__ == "__main__":
    main()
