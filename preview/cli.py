"""``nmpreview``: render an ``.nmpack`` with view-dependent LOD (console script).

    nmpreview car.nmpack -o frame.png [--size 1024x768] [--camera auto |
        --eye X,Y,Z --target X,Y,Z --up X,Y,Z] [--fov 35] [--pixel-error 0.67]
        [--shading vertex|normalmap|lut|envmap|isophotes|reflection-lines] [--env FILE.exr] [--msaa 4]
        [--normal-lookup p2-parallax|linear]
    nmpreview car.nmpack --path orbit.json -o frames/%04d.png --stats stats.csv
    nmpreview car.nmpack --compare --json
    nmpreview car.nmpack --mesh-out frame.ply [camera options as above] [-o frame.png]
    nmpreview car.nmpack --patch-errors errors.json --mesh-out cut.ply [-o cut.png]
    nmpreview car.nmpack --window [camera, --shading, --pixel-error, --env, --msaa options as above]
        [--screenshot shot.png | shots/%02d.png] [--exit-after-screenshot]

--mesh-out writes the triangles of the frame as binary PLY (``preview.meshio``:
float64 positions, per-face ``patch``); no PNG is needed, and with -o the same
frame is rendered too (one LOD state for both files). With --patch-errors
(a JSON list, one error in mm per patch, null = skip the patch) the meshes
are the cut at those errors instead of the camera's: every patch with an
error is tessellated, none is culled; -o then renders those meshes from the
camera. Neither combines with --path (one frame), --patch-errors not with
--stats.

--window opens a window (``preview.window``: needs a display; under
xvfb-run without one): left drag orbits, right / middle / shift+left drag
pans, the wheel zooms, 1..6 pick the shading, +/- double / halve the pixel
tolerance, R resets the camera, P or F12 writes a screenshot (--screenshot;
default nmpreview-NNNN.png here), Esc or Q closes. --exit-after-screenshot
closes once the first one is written. It takes no -o, --path, --compare,
--mesh-out, --patch-errors, --stats or --json.

Exit codes are nmcompile's: 64 usage, 65 bad input, 66 missing input,
70 no OpenGL context, 73 output not creatable, 74 I/O.
"""

from __future__ import annotations

import csv
import io
import json
import logging
import time
from pathlib import Path

import click
import numpy as np

from nmcompile.console import check_output, emit_json, refuse_overwrite, require_input, run_guarded, setup_logging
from nmcompile.errors import BadInputError, OptionsError
from nmcompile.files import atomic_write

log = logging.getLogger("nmcompile.preview")

STAT_FIELDS = ("frame", "visible", "frustum_culled", "backface_culled", "triangles", "vertices", "seam_vertices",
               "retessellated", "new_triangles", "updated_triangles", "forced_triangles", "deferred", "cuts", "max_error_px", "mean_error_px",
               "ms_view", "ms_cut", "ms_tessellate", "ms_render")


def _vec3(text, name):
    try:
        v = tuple(float(x) for x in text.split(","))
    except ValueError:
        v = ()
    if len(v) != 3 or not all(np.isfinite(v)):
        raise OptionsError(f"preview: --{name} needs three numbers X,Y,Z, got {text!r}")
    return v


def _size(text):
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise OptionsError(f"preview: --size needs WIDTHxHEIGHT, got {text!r}") from None
    return w, h


def write_png(path, rgba: np.ndarray) -> None:
    """Atomically (``nmcompile.files.atomic_write``): whole or not at all."""
    from PIL import Image

    image = Image.fromarray(rgba, "RGBA")
    atomic_write(path, lambda tmp: image.save(tmp, format="PNG", optimize=False))


def _write_text(path, text: str) -> None:
    atomic_write(path, lambda tmp: tmp.write_text(text))


def read_patch_errors(path, n_patches: int) -> np.ndarray:
    """The --patch-errors file: a JSON list of one error (mm, > 0) per patch,
    null or Infinity to skip a patch; (P,) float64 with inf for skipped ones.
    Anything else is a one-line BadInputError (exit 65) naming the file."""
    try:
        data = json.loads(Path(path).read_text(encoding="utf-8"))
    except UnicodeDecodeError:
        raise BadInputError(f"{path}: --patch-errors is not a UTF-8 JSON file") from None
    except json.JSONDecodeError as exc:
        raise BadInputError(f"{path}: --patch-errors is not valid JSON: {exc.msg} at line {exc.lineno} "
                            f"column {exc.colno}") from None
    if not isinstance(data, list):
        raise BadInputError(f"{path}: --patch-errors must be a JSON list of errors in mm, one per patch, "
                            f"not a {type(data).__name__}")
    if len(data) != n_patches:
        raise BadInputError(f"{path}: --patch-errors has {len(data)} errors, the model has {n_patches} patches")
    bad = [k for k, x in enumerate(data)
           if not (x is None or (isinstance(x, (int, float)) and not isinstance(x, bool)))]
    if bad:
        raise BadInputError(f"{path}: --patch-errors entry {bad[0]} is {json.dumps(data[bad[0]])}: "
                            "expected a number of mm or null")
    e = np.array([np.inf if x is None else float(x) for x in data], dtype=np.float64)
    wrong = np.nonzero(~(e > 0))[0]  # NaN, zero, negative
    if len(wrong):
        raise BadInputError(f"{path}: --patch-errors entry {int(wrong[0])} is {data[int(wrong[0])]}: "
                            "errors must be > 0 mm (null skips a patch)")
    return e


def _write_mesh(path, meshes, comments) -> tuple[int, int]:
    from .meshio import concatenate, write_ply

    xyz, tri, patch = concatenate(meshes)
    write_ply(path, xyz, tri, patch, comments)
    return len(xyz), len(tri)


def _frame_path(pattern: str, k: int) -> Path:
    if "%" in pattern:
        try:
            return Path(pattern % k)
        except (TypeError, ValueError):
            raise OptionsError(f"preview: -o {pattern!r}: a frame pattern needs one %d") from None
    p = Path(pattern)
    if p.suffix.lower() == ".png":
        return p.with_name(f"{p.stem}_{k:04d}.png")
    return p / f"frame_{k:04d}.png"


@click.command(context_settings={"help_option_names": ["-h", "--help"]})
@click.argument("model", type=click.Path(dir_okay=False))
@click.option("-o", "--output", help="PNG to write; with --path a pattern (frames/%04d.png) or a folder.")
@click.option("--mesh-out", type=click.Path(dir_okay=False),
              help="Write the frame's triangles (or the --patch-errors cut's) as binary PLY; -o is then optional.")
@click.option("--patch-errors", type=click.Path(dir_okay=False),
              help="JSON list of one error (mm) per patch, null to skip: mesh (and -o render) that cut, no culling.")
@click.option("--size", default="1024x768", show_default=True, help="Image size WIDTHxHEIGHT.")
@click.option("--camera", type=click.Choice(["auto"]), default="auto", show_default=True,
              help="auto frames the whole model (unless --eye is given).")
@click.option("--eye", help="Camera position X,Y,Z (model units).")
@click.option("--target", help="Point looked at X,Y,Z (default: the model's centre).")
@click.option("--up", default="0,0,1", show_default=True, help="Up direction X,Y,Z.")
@click.option("--fov", type=float, default=35.0, show_default=True, help="Vertical field of view, degrees.")
@click.option("--pixel-error", type=float, default=0.67, show_default=True,
              help="Screen-space tolerance of the tessellation, pixels.")
@click.option("--shading", type=click.Choice(["vertex", "normalmap", "lut", "envmap", "isophotes",
                                              "reflection-lines"]), default="normalmap", show_default=True)
@click.option("--env", type=click.Path(dir_okay=False), help="Latitude-longitude OpenEXR for --shading envmap.")
@click.option("--normal-lookup", type=click.Choice(["p2-parallax", "linear"]), default="p2-parallax", show_default=True,
              help="Normal-map texture coordinates: quadratic with one parallax step, or linear per triangle.")
@click.option("--msaa", type=click.IntRange(0, 64), default=4, show_default=True,
              help="Multisamples per pixel of the shading modes (0: off); --compare's buffers never are.")
@click.option("--path", "path_file", type=click.Path(dir_okay=False), help="Camera keyframes (JSON): render a sequence.")
@click.option("--budget-new", type=int, default=1000, show_default=True,
              help="With --path or --window: triangles per frame for patches entering the view.")
@click.option("--budget-updated", type=int, default=10000, show_default=True,
              help="With --path or --window: triangles per frame for re-tessellated patches.")
@click.option("--stats", "stats_file", type=click.Path(dir_okay=False),
              help="Per-frame statistics, .csv or .json.")
@click.option("--compare", is_flag=True, help="Measure normal error against an exact-normal reference frame.")
@click.option("--json", "as_json", is_flag=True, help="Print the result as JSON.")
@click.option("--window", is_flag=True, help="Show the model in an interactive window (needs a display).")
@click.option("--screenshot", type=click.Path(dir_okay=False),
              help="With --window: PNG of P / F12, or a numbered pattern shots/%02d.png [nmpreview-NNNN.png].")
@click.option("--exit-after-screenshot", is_flag=True, help="With --window: close once a screenshot is written.")
@click.option("-q", "--quiet", is_flag=True, help="Errors only.")
@click.option("-v", "--verbose", count=True, help="More detail.")
def command(model, output, mesh_out, patch_errors, size, camera, eye, target, up, fov, pixel_error, shading, env,
            normal_lookup, msaa,
            path_file, budget_new, budget_updated, stats_file, compare, as_json, window, screenshot,
            exit_after_screenshot, quiet, verbose):
    """Render MODEL.nmpack with view-dependent LOD and normal maps."""
    from .lod import Lod, LodOptions
    from .render import Renderer, load_environment
    from .scene import load_scene
    from .view import Camera, auto_camera, load_path

    setup_logging(quiet, verbose)
    LodOptions(pixel_error=pixel_error).validate()  # the one check, before the pack is read
    if window:
        clash = [flag for flag, given in (("-o", output), ("--path", path_file), ("--compare", compare),
                                          ("--mesh-out", mesh_out), ("--patch-errors", patch_errors),
                                          ("--stats", stats_file), ("--json", as_json)) if given]
        if clash:
            hint = " (--screenshot writes PNGs of the window)" if clash[0] == "-o" else ""
            raise OptionsError(f"preview: --window shows frames on screen; it does not combine with {clash[0]}{hint}")
    elif screenshot or exit_after_screenshot:
        raise OptionsError("preview: --screenshot and --exit-after-screenshot need --window")
    elif not output and not compare and not mesh_out:
        raise OptionsError("preview: give -o FILE.png, --mesh-out FILE.ply (or --compare)")
    if patch_errors and not (output or mesh_out):
        raise OptionsError("preview: --patch-errors needs --mesh-out FILE.ply or -o FILE.png")
    if path_file and (mesh_out or patch_errors):
        raise OptionsError("preview: --mesh-out and --patch-errors write one frame; they do not combine with --path")
    if patch_errors and stats_file:
        raise OptionsError("preview: --stats has no frame statistics to write with --patch-errors")
    if output and mesh_out and Path(output).resolve() == Path(mesh_out).resolve():
        raise OptionsError("preview: -o and --mesh-out name the same file")
    if budget_new < 0 or budget_updated < 0:
        raise OptionsError("preview: budgets must be >= 0 triangles")
    w, h = _size(size)
    require_input(model)
    if env:
        require_input(env)
    if path_file:
        require_input(path_file)
    if patch_errors:
        require_input(patch_errors)
    # an output over an input would destroy it (exit 73)
    inputs = [Path(x) for x in (model, env, path_file, patch_errors) if x]
    if window:
        from .window import WindowOptions, require_display, screenshot_path

        wopts = WindowOptions(shading=shading, pixel_error=pixel_error, msaa=msaa, lookup=normal_lookup,
                              budget_new=budget_new,
                              budget_updated=budget_updated, screenshot=screenshot,
                              exit_after_screenshot=exit_after_screenshot, title=f"nmpreview {Path(model).name}")
        wopts.validate()
        if screenshot:
            refuse_overwrite(check_output(screenshot_path(screenshot, 1)), inputs)
        require_display()  # before the pack is read: no display fails at once (exit 70)
    if output and not path_file:
        refuse_overwrite(check_output(output), inputs)
    if stats_file:
        refuse_overwrite(check_output(stats_file), inputs, [Path(output)] if output else [])
    if mesh_out:
        refuse_overwrite(check_output(mesh_out), inputs, [Path(x) for x in (output, stats_file) if x])
    scene = load_scene(model)
    errors = read_patch_errors(patch_errors, scene.n_patches) if patch_errors else None
    environment = load_environment(env) if env else None
    centre, radius = scene.bounds
    if eye:
        cam = Camera(_vec3(eye, "eye"), _vec3(target, "target") if target else tuple(centre), _vec3(up, "up"),
                     fov, w, h)
        cam.validate()
        cam = cam.with_depth_range(centre, radius)
    else:
        cam = auto_camera(scene.bounds, (w, h), fov, up=_vec3(up, "up"), points=scene.proxy.framing_points)
        cam.validate()
    if window:
        from .window import run_window

        run_window(scene, cam, wopts, environment)
        return
    renderer = Renderer(scene, environment, samples=msaa, lookup=normal_lookup) if (output or compare) else None  # --mesh-out alone needs no OpenGL
    mapped = shading != "vertex"
    source = f"source {Path(model).name} patches {scene.n_patches}"
    if compare:
        from .compare import compare as run_compare

        res = run_compare(scene, renderer, cam, pixel_error)
        if as_json:
            emit_json(res)
        else:
            for k in ("vertex", "normalmap", "normalmap_relaxed"):
                r = res[k]
                click.echo(f"{k}: mean {r['mean_deg']:.3f} deg, p95 {r['p95_deg']:.3f} deg over {r['pixels']} pixels "
                           f"(dropped {r['pixels_dropped']}: {r['pixels_other_patch']} another patch, "
                           f"{r['pixels_uncovered']} uncovered; all covered: mean {r['covered']['mean_deg']:.3f} deg)")
            click.echo(f"triangles: {res['triangles']} (reference {res['reference_triangles']})")
        if not output and not mesh_out:
            return
    if errors is not None:
        from .lod import tessellate_cut

        t = time.perf_counter()
        meshes = tessellate_cut(scene, errors)[0]
        ms = (time.perf_counter() - t) * 1e3
        n_vert, n_tri = _write_mesh(mesh_out, meshes, ["nmpreview --patch-errors cut", source]) if mesh_out else (
            sum(len(m.xyz) for m in meshes.values()), sum(len(m.triangles) for m in meshes.values()))
        if output:
            write_png(output, renderer.render(meshes, cam, shading))
        ratio = [m.error / m.target for m in meshes.values() if len(m.triangles)]
        res = dict(patches=scene.n_patches, tessellated=len(meshes),
                   empty=sorted(i for i, m in meshes.items() if not len(m.triangles)), triangles=n_tri,
                   vertices=n_vert, max_error_ratio=float(max(ratio)) if ratio else 0.0, ms_tessellate=ms)
        log.info("cut: %d patches tessellated, %d triangles, %d without triangles", len(meshes), n_tri,
                 len(res["empty"]))
        if as_json:
            emit_json(res)
        return
    if path_file:
        cams = load_path(path_file, scene.bounds, (w, h), fov)
        paths = [_frame_path(output, k) for k in range(len(cams))] if output else []
        for p in paths[:1]:  # before the first frame: a missing or read-only folder fails now, not after it
            check_output(p)
        for p in paths:
            refuse_overwrite(p, inputs)
        lod = Lod(scene, LodOptions(pixel_error=pixel_error, normal_mapped=mapped, budget_new=budget_new,
                                    budget_updated=budget_updated))
    else:
        cams = [cam]
        paths = [Path(output)] if output else []
        lod = Lod(scene, LodOptions(pixel_error=pixel_error, normal_mapped=mapped))
    rows = []
    for k, c in enumerate(cams):
        meshes, stats = lod.frame(c)
        if mesh_out:
            _write_mesh(mesh_out, meshes, ["nmpreview frame", source, f"pixel_error {pixel_error!r} shading {shading}",
                                           "eye %r %r %r target %r %r %r fov %r size %dx%d" % (
                                               *map(float, c.eye), *map(float, c.target), float(c.fov_deg), w, h)])
        t = time.perf_counter()
        if paths:
            write_png(paths[k], renderer.render(meshes, c, shading))
        stats["ms_render"] = (time.perf_counter() - t) * 1e3
        rows.append({f: stats[f] for f in STAT_FIELDS})
        log.info("frame %d: %d patches, %d triangles, max error %.2f px", k, stats["visible"], stats["triangles"],
                 stats["max_error_px"])
    if stats_file:
        if str(stats_file).lower().endswith(".json"):
            _write_text(stats_file, json.dumps(rows, indent=1) + "\n")
        else:
            buf = io.StringIO()
            wr = csv.DictWriter(buf, fieldnames=STAT_FIELDS, lineterminator="\n")
            wr.writeheader()
            wr.writerows(rows)
            _write_text(stats_file, buf.getvalue())
    if as_json and not compare:
        emit_json(rows if path_file else rows[0])


def main(argv=None):
    """Entry point of nmpreview: nmcompile's failure-to-exit-code mapping."""
    run_guarded(command, argv, "nmpreview")


if __name__ == "__main__":
    main()
