"""
``python -m sb3_elue.envs [ID ...]``: the registered task families with their keyword arguments and defaults (read
from the factories' signatures); with ids, those families, one argument a line with its description.
"""

import argparse
import sys
from collections.abc import Sequence

import gymnasium as gym

from sb3_elue.envs.registry import describe, families, find_family

HEADER = """sb3_elue task families: gym.make(ID, **kwargs) after `import sb3_elue`, or gym.make("sb3_elue:" + ID) without it.
Keyword arguments below with their defaults; `python -m sb3_elue.envs ID` describes each one. See docs/envs.md.
"""


def main(argv: Sequence[str] | None = None) -> int:
    """
    Print the families (all, or those of the given ids); an unknown id prints why and returns 2.

    :param argv: the ids (default: ``sys.argv[1:]``)
    :return: the exit status
    """
    parser = argparse.ArgumentParser(prog="python -m sb3_elue.envs", description=__doc__)
    parser.add_argument("ids", nargs="*", help="registered ids, e.g. sb3_elue/PointGoal-v0 (default: every family)")
    args = parser.parse_args(argv)
    if not args.ids:
        print(HEADER)
        print("\n\n".join(describe(family) for family in families()))
        return 0
    try:
        chosen = [find_family(env_id) for env_id in args.ids]
    except (gym.error.Error, ValueError, ModuleNotFoundError) as error:
        print(error, file=sys.stderr)
        return 2
    print("\n\n".join(describe(family, arguments=True) for family in chosen))
    return 0


if __name__ == "__main__":
    sys.exit(main())
