"""One case of ``test_read_parallel`` in a fresh interpreter: ``python _read_parallel_case.py CASE MODEL``.

The faces convert in forks only where the process has a single thread (a fork copies only the
calling thread, and another's locks with it); a pytest process has others by then (loky's and
dask's), so each case runs here and prints one JSON line: the sha256 of the read with jobs 1 and
of the read(s) under test, and the ``nmcompile.read`` log lines of the parallel reads.
"""

from __future__ import annotations

import json
import os
import sys

import nmcompile  # noqa: F401  first: it sets the arithmetic before numpy is imported (cpu_profile)

from _forked_case import digest as _digest, kept_log


def digest(r) -> str:
    return _digest(dict(r.groups, _meta={"skipped": repr(r.skipped), "attrs": repr(sorted(r.attrs.items()))}))


def main(case: str, path: str) -> dict:
    from nmcompile import cad_faces, cad_parallel
    from nmcompile.read import ReadOptions, read
    from nmcompile.read_guard import guarded_read

    log = kept_log("nmcompile.read")
    if case == "fast":  # faces that convert faster than the threshold (1 s each: every face is)
        cad_parallel.MIN_FACE_S = 1.0
        one = digest(read(path))
        return dict(one=one, parallel=[digest(read(path, jobs=2))], log=log)
    cad_parallel.MIN_FACE_S = 0.0  # the other cases: forks whatever a face costs
    if case == "nurbsconvert":  # cylinders and cones through NurbsConvert, in the sequential read too
        real = cad_faces.convert_face

        def convert(face, topo):
            if cad_faces._surface_type(face) in ("Cylinder", "Cone"):
                return cad_faces._nurbs_convert_face(face, topo)
            return real(face, topo)

        cad_faces.convert_face = convert
    one = digest(read(path))
    out = dict(one=one, log=log)
    if case == "plain":
        out["parallel"] = [digest(read(path, jobs=2)), digest(read(path, jobs=3))]
        out["guarded"] = digest(guarded_read(path, ReadOptions(), jobs=2))
        return out
    cad_parallel.MIN_FACES = 8  # runs of 8 faces: small models spread over several processes
    if case == "refused":
        real, seen = cad_parallel._Merge._agrees, [0]

        def agrees(self, j, journal):
            seen[0] += 1
            return seen[0] % 3 != 0 and real(self, j, journal)

        cad_parallel._Merge._agrees = agrees
        out["parallel"] = [digest(read(path, jobs=5))]
        out["refused"] = seen[0] // 3
    elif case == "dead":
        cad_parallel._convert_run = lambda run, convert, keys: os._exit(3)
        out["parallel"] = [digest(read(path, jobs=3))]
    elif case == "nurbsconvert":
        out["parallel"] = [digest(read(path, jobs=6))]
    return out


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1], sys.argv[2])))
