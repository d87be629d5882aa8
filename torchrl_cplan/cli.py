"""The ``cplan`` command line.

Subcommands are registered per group (``cplan data ...`` here); a later group (``cplan train ...``) adds a function
``_add_<group>(subparsers)`` that builds its parser and sets ``func`` on it, and appends it to :data:`GROUPS`.

Examples:
    cplan data list
    cplan data make hopper-medium-expert --policies ../shared/behavior_policies
    cplan data make pointmaze-umaze --steps 20000 --seed 1 --root /tmp/datasets --overwrite
    cplan data references --maze umaze --episodes 50
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

__all__ = ["GROUPS", "build_parser", "main"]

_DATA_NOTE = (
    "Datasets are D4RL-style, generated locally on Gymnasium v5 MuJoCo and Gymnasium-Robotics PointMaze; "
    "they are not the D4RL files and their scores are not published D4RL numbers."
)


def _cmd_data_list(args: argparse.Namespace) -> int:
    from torchrl_cplan.data.generation.recipes import RECIPES

    for recipe in RECIPES.values():
        mark = "present" if recipe.exists(args.root) else "-"
        print(f"{recipe.name:28s} {recipe.dataset_id:36s} {recipe.default_steps:>9d}  {mark}")
    return 0


def _cmd_data_make(args: argparse.Namespace) -> int:
    from torchrl_cplan.data.generation.recipes import get_recipe, make_dataset

    recipe = get_recipe(args.name)
    start = time.perf_counter()
    dataset_id = make_dataset(
        recipe.name,
        steps=args.steps,
        seed=args.seed,
        policies_dir=args.policies,
        root=args.root,
        overwrite=args.overwrite,
        progress=not args.quiet,
    )
    elapsed = time.perf_counter() - start
    print(f"wrote {dataset_id} in {elapsed:.1f} s. {_DATA_NOTE}")
    return 0


def _cmd_data_references(args: argparse.Namespace) -> int:
    from torchrl_cplan.data.generation.maze import MAZE_ENVS, evaluate_maze_policy

    mazes = list(MAZE_ENVS) if args.maze == "all" else [args.maze]
    out = {}
    for maze in mazes:
        out[f"pointmaze-{maze}"] = {
            policy: evaluate_maze_policy(maze, policy, n_episodes=args.episodes, seed=args.seed)
            for policy in ("random", "controller")
        }
    print(json.dumps(out, indent=2))
    return 0


def _add_data(subparsers) -> None:
    data = subparsers.add_parser(
        "data", help="generate and list the local offline datasets", description=f"Offline datasets. {_DATA_NOTE}"
    )
    sub = data.add_subparsers(dest="data_command", required=True, metavar="{list,make,references}")
    root_help = (
        "Minari datasets root (default: $MINARI_DATASETS_PATH, else ~/.minari/datasets); load the result "
        "with MINARI_DATASETS_PATH set to it"
    )

    p_list = sub.add_parser(
        "list",
        help="known recipes, their dataset ids, default sizes and which are present",
        description="List the known dataset recipes: name, local Minari id, default number of "
        "steps (paper Table 4), and whether it is present under the datasets root.",
    )
    p_list.add_argument("--root", default=None, help=root_help)
    p_list.set_defaults(func=_cmd_data_list)

    p_make = sub.add_parser(
        "make",
        help="generate one dataset and save it atomically",
        description="Generate one dataset (deterministic given --seed) and rename it into place "
        "only when complete; an interrupted run leaves nothing behind. "
        f"{_DATA_NOTE}",
    )
    p_make.add_argument(
        "name",
        help="recipe name, e.g. hopper-medium-expert, walker2d-medium-replay, pointmaze-umaze "
        "(see `cplan data list`), or its dataset id cplan/<task>/<kind>-v0",
    )
    p_make.add_argument(
        "--policies",
        default=None,
        help="behavior-policy directory holding manifest.json and the .npz actors "
        "(default: $TORCHRL_CPLAN_POLICIES); each file's sha256 is checked",
    )
    p_make.add_argument(
        "--steps",
        type=int,
        default=None,
        help="number of transitions (default: the recipe's size; for medium-replay the frame budget "
        "of the SAC run, which stops earlier once it reaches medium level)",
    )
    p_make.add_argument("--seed", type=int, default=0, help="generation seed (default 0)")
    p_make.add_argument("--root", default=None, help=root_help)
    p_make.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing dataset of the same id (atomically, only once the new one is done)",
    )
    p_make.add_argument("--quiet", action="store_true", help="no progress bar")
    p_make.set_defaults(func=_cmd_data_make)

    p_ref = sub.add_parser(
        "references",
        help="measure the PointMaze reference returns (random and controller)",
        description="Mean return of uniform random actions and of the noiseless waypoint "
        "controller under the PointMaze evaluation protocol (continuing_task=True, "
        "reset_target=False, sparse reward, 300/600/800-step episodes).",
    )
    p_ref.add_argument("--maze", default="all", choices=["all", "umaze", "medium", "large"], help="which maze")
    p_ref.add_argument("--episodes", type=int, default=50, help="episodes per policy (default 50)")
    p_ref.add_argument("--seed", type=int, default=0, help="first reset seed (default 0)")
    p_ref.set_defaults(func=_cmd_data_references)


GROUPS = [_add_data]


def build_parser() -> argparse.ArgumentParser:
    """The ``cplan`` argument parser with every registered command group."""
    parser = argparse.ArgumentParser(prog="cplan", description="torchrl_cplan: planning with consistency models.")
    subparsers = parser.add_subparsers(dest="command", required=True, metavar="{data}")
    for add_group in GROUPS:
        add_group(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``cplan`` console script; returns the exit status.

    Errors a user can fix (unknown dataset, missing or mismatched policy file, existing dataset) are reported on
    stderr as one line, with exit status 2.
    """
    args = build_parser().parse_args(argv)
    if getattr(args, "root", None):
        os.environ["MINARI_DATASETS_PATH"] = os.path.abspath(os.path.expanduser(args.root))
    from torchrl_cplan.data.generation.policies import PolicyFileError

    try:
        return args.func(args)
    except (KeyError, FileExistsError, PolicyFileError, ValueError) as err:
        message = err.args[0] if isinstance(err, KeyError) and err.args else err
        print(f"cplan: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
