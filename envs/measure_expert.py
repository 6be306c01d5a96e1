"""`python -m envs.measure_expert [--scene NAME | --config EXPERIMENT] ...`: the scene's own
`envs.<scene>.measure_expert` (`envs.tabletop.measure_expert`, `envs.aloha.measure_expert`),
which reads the other flags (`--help` after the scene). The scene is --scene, else --config's
experiment's, else the tabletop.
"""

import envs
from vlp_jax import errors


def main(argv=None):
    return envs.run_scene_command("measure_expert", argv)


if __name__ == "__main__":
    errors.run_main(main)
