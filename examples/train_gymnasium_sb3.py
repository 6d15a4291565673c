"""Train karl's env from gymnasium's registry with a plain stable-baselines3 script.

``karl/DynamicGrasp-v0`` is registered when karl is imported; the options are those of
:func:`karl.task.gym_env.make_dynamic_grasp`.  The default step count only shows the loop runs
(seconds); real training takes millions of steps (``karl train`` runs the whole curriculum)::

    python examples/train_gymnasium_sb3.py --steps 256
"""

import argparse

import gymnasium as gym
from stable_baselines3 import PPO
from stable_baselines3.common.env_util import make_vec_env

import karl  # noqa: F401  (registers karl/DynamicGrasp-v0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=256, help="PPO environment steps")
    ap.add_argument("--object", default="coffee cup", help="registry name or alias")
    ap.add_argument("--stage", type=int, default=5, help="curriculum stage (0..5)")
    ap.add_argument("--motion", default=None, help="motion pattern, e.g. arc, sinusoid, bspline (default: the stage's)")
    ap.add_argument("--envs", type=int, default=1, help="parallel gymnasium envs (DummyVecEnv)")
    ap.add_argument("--out", default=None, help="save the SB3 model here (.zip)")
    args = ap.parse_args()

    options = {"object": args.object, "stage": args.stage, "motion": args.motion}
    venv = make_vec_env("karl/DynamicGrasp-v0", n_envs=args.envs, seed=0, env_kwargs=options)
    model = PPO("MlpPolicy", venv, n_steps=64, batch_size=64, n_epochs=2, seed=0, device="cpu", verbose=0)
    model.learn(total_timesteps=args.steps)
    probe = gym.make("karl/DynamicGrasp-v0", **options)
    obs, _ = probe.reset(seed=1)
    action, _ = model.predict(obs, deterministic=True)
    print(f"trained {model.num_timesteps} steps on {args.object!r} (stage {args.stage}); first action {action.round(3)}")
    if args.out:
        model.save(args.out)
    venv.close()
    probe.close()


if __name__ == "__main__":
    main()
