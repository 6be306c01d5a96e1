"""`python -m envs.bench [--scene NAME | --config EXPERIMENT] ...`: the scene's own
`envs.<scene>.bench` (`envs.tabletop.bench`, `envs.aloha.bench`), which reads the other flags
(`--help` after the scene). The scene is --scene, else --config's experiment's, else the tabletop.
"""

import envs
from vlp_jax import errors


def main(argv=None):
    return envs.run_scene_command("bench", argv)


if __name__ == "__main__":
    errors.run_main(main)
