"""Refinement of any method's pose: "none", or "icp", the point-to-plane ICP of the Open3D
baselines (gave.open3d_baselines.icp_refine) from the method's pose on the pair's points.

One mechanism for the option and the names: --refine icp (gave.evaluate, gave.compare,
gave.register) or refine="icp" (Registrar, register_pair) refines a method's pose, and a
method name ending in "+icp" (gave+icp, o3d-fpfh+icp) is its method so refined. A refined
row of a table is its method's row + " + ICP"."""

import numpy as np

from .errors import UserError

REFINEMENTS = ("none", "icp")
_SUFFIX = {"icp": "+icp"}  # of a method's name
_LABEL = {"icp": "ICP"}  # of a table's row
HELP = ("refine every method's pose by point-to-plane ICP on the pair's points (icp; needs open3d, the baselines "
        "extra) or not (none, the default)")
ROWS_HELP = HELP + ": each row followed by its refined one, 'NAME + ICP'"  # gave.evaluate's and gave.compare's


class Unavailable(UserError, ImportError):
    """A refinement that cannot run here (icp without open3d): the message names it and how
    to install what it needs (an ImportError, as the Open3D baselines' own)."""


def check(refine):
    if refine not in REFINEMENTS:
        raise ValueError(f"refine: expected one of {', '.join(REFINEMENTS)}, got {refine!r}")


def split(name):
    """(method, refinement) of a method's name: o3d-fpfh+icp -> (o3d-fpfh, icp), sift -> (sift, none)."""
    for refine, suffix in _SUFFIX.items():
        if name.endswith(suffix):
            return name[:-len(suffix)], refine
    return name, "none"


def join(method, refine):
    """The name of `method` refined by `refine`: gave, icp -> gave+icp; gave, none -> gave."""
    check(refine)
    return method + _SUFFIX.get(refine, "")


def combine(name, refine):
    """(method, refinement) of a method's name with a refine option on top: gave+icp with
    refine icp is gave+icp (one ICP), gave with icp is gave+icp, either with none as named."""
    check(refine)
    method, own = split(name)
    return method, own if refine == "none" else refine


def row(name, refine):
    """The row of a table's row `name` refined by `refine`: "GAVE" -> "GAVE + ICP"."""
    check(refine)
    return name if refine == "none" else f"{name} + {_LABEL[refine]}"


def add_flag(parser, help=HELP):
    parser.add_argument("--refine", choices=REFINEMENTS, default="none", help=help)
    return parser


def require(refine):
    """Nothing where `refine` can run here, else Unavailable, one line that names it:
    "refine icp: point-to-plane ICP needs open3d: pip install ..." (a command line puts
    "--" before it)."""
    check(refine)
    if refine == "icp":
        from . import open3d_baselines  # here: open3d_baselines names its "+icp" baselines with this module

        try:
            open3d_baselines.require("point-to-plane ICP needs")
        except ImportError as e:
            raise Unavailable(f"refine {refine}: {e}") from None


def refine_pose(refine, p0, p1, Rt):
    """Rt (3, 4) float64, the pose Rt (view 0's points into view 1) refined by `refine` on
    the pair's points p0 (N, 3) and p1 (M, 3) (gave.open3d_baselines.points); "none" gives
    Rt itself."""
    require(refine)
    if refine == "none":
        return np.asarray(Rt, dtype=np.float64)
    from . import open3d_baselines

    return open3d_baselines.icp_refine(p0, p1, Rt)
