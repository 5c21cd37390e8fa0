"""python -m gave: the main job (gave.demo)."""

from .demo import main

main()
