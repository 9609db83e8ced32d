"""Rendering with moderngl on a headless EGL context (Mesa llvmpipe without a GPU).

Shading modes (``SHADINGS``):

- ``vertex``: Phong lighting per vertex, interpolated (the paper's "OpenGL");
- ``normalmap``: Phong per pixel with the normal read from the atlas
  (bilinear, float16);
- ``lut``: per pixel, the atlas index map (nearest) into the 8,192-normal table;
- ``envmap``: normal-mapped lookups into a diffuse and a Phong-prefiltered
  specular latitude-longitude environment (``--env FILE.exr`` or a built-in
  studio environment);
- ``isophotes``: bands of equal n.l, normal-mapped;
- ``reflection-lines``: the reflection of parallel light lines, normal-mapped.

Both stripe modes are box-filtered over each pixel's footprint and never
drawn narrower than ``STRIPE_PX`` (3) pixels: where the bands would crowd
closer, their period doubles, blended between octaves as a mipmap is.
The shading modes are drawn with ``samples``-fold multisampling (4; 0 turns
it off); the measurement buffers never are.

The normal map is read at texture coordinates corrected per triangle
(``lookup="p2-parallax"``, the default; ``preview/shading_data.py``):
Newton steps move the lookup to where the view ray meets the triangle's P2
surface (its corners and the surface points closest to its edges'
midpoints) instead of the flat triangle, and st there is interpolated
quadratically (P2) over the triangle, either st itself or (u, v) mapped
through a table of t(u, v), whichever is the closer for that triangle.
The triangles are then drawn un-indexed, each with its constants as flat
attributes.  ``nmpreview --compare`` (1024x768, auto camera; mean normal
error of normal-map over per-vertex shading on the same triangles), at 4
px, 0.7.2's lookup (one step onto the tangent plane of the Phong
tessellation, P2 st) -> this one: filleted_part 0.247 -> 0.099, car_body
0.196 -> 0.120, wheel_rim 0.304 -> 0.188, headphone 0.462 -> 0.251,
propeller 0.478 -> 0.287, sunglasses lens 0.488 -> 0.251 (the module doc of
``shading_data`` has the steps).  Earlier: linear -> p2-parallax (Phong, P2 st)
filleted_part 0.76 -> 0.27, car_body 0.87 -> 0.31 at 4 px; the shift
stopping at the triangle's edge, wheel_rim 0.45 -> 0.41 (grazing rays read
flipped texels otherwise).  Triangles whose vertex normals are exact to
half their patch's normal-map error (at least 0.25 deg) are shaded with the
vertex normals at the shifted point (``shading_data.vertex_normals_suffice``):
wheel_rim 0.41 -> 0.37 at 4 px, 0.53 -> 0.30 at 0.67 px; sunglasses_lens
2.81 -> 1.59 at 0.67 px (0.4.2 packs).  The car body's orbit draws a
frame about 15-20 ms slower than with 0.7.2's lookup on llvmpipe (Newton
steps and four table fetches per fragment); the constants of a frame's new
meshes are computed together (``shading_data.batch``).  ``lookup="linear"`` keeps
the old lookup (interpolated st, indexed triangles), for comparison and for
``compare.decompose_frame``, which describes it.  ``vertex``, ``lut`` and
the ``normals-vertex`` / ``surface-id`` / ``facing`` buffers do not change.

Internal modes ``normals-vertex`` / ``normals-map`` write the unit normal
and ``surface-id`` the patch id and (u, v) into a float framebuffer, for
``--compare``; ``facing`` writes front / back faces, for the crack test.

Positions are sent relative to the eye (float64 subtraction, then float32),
so large coordinates do not cost depth or position precision.

Example::

    r = Renderer(scene)                 # lookup="linear": the old lookup
    rgba = r.render(meshes, camera, "normalmap")   # (H, W, 4) uint8
"""

from __future__ import annotations

import numpy as np

from nmcompile.errors import BadInputError, NmError, OptionsError

SHADINGS = ("vertex", "normalmap", "lut", "envmap", "isophotes", "reflection-lines")
_MODE = {"vertex": 0, "normalmap": 1, "lut": 2, "envmap": 3, "isophotes": 4, "reflection-lines": 5,
         "normals-vertex": 10, "normals-map": 11, "surface-id": 12, "facing": 13}
FLOAT_MODES = ("normals-vertex", "normals-map", "surface-id")
LOOKUPS = ("p2-parallax", "linear")
# the modes whose normal comes from the atlas through the texture lookup
# (``lut`` keeps the linear lookup: its nearest index map is not what this targets)
_LOOKUP_MODES = ("normalmap", "envmap", "isophotes", "reflection-lines", "normals-map")


class RenderError(NmError):
    """No OpenGL context could be created (exit 70, a software problem here)."""

    exit_code = 70


_VS = """
#version 330
in vec3 in_pos; in vec3 in_normal; in vec2 in_tex; in vec4 in_color; in vec4 in_info;
in vec4 in_t0; in vec4 in_t1; in vec4 in_t2; in vec4 in_t3; in vec4 in_t4; in vec4 in_t5; in vec4 in_t6; in vec4 in_t7;
uniform mat4 u_mvp; uniform int u_mode; uniform vec3 u_light; uniform vec2 u_atlas; uniform int u_lookup;
out vec3 v_normal; out vec3 v_view; out vec2 v_tex; out vec4 v_color; out vec4 v_info; out vec3 v_lit;
out vec2 v_texel; out vec3 v_bary; flat out vec4 v_t[8];
vec3 phong(vec3 n, vec3 v, vec3 albedo) {
    float d = max(dot(n, u_light), 0.0);
    vec3 h = normalize(u_light + v);
    float s = pow(max(dot(n, h), 0.0), 48.0) * step(0.0, dot(n, u_light));
    return albedo * (0.18 + 0.82 * d) + vec3(0.35 * s);
}
void main() {
    gl_Position = u_mvp * vec4(in_pos, 1.0);
    v_normal = in_normal; v_view = -in_pos; v_tex = (in_tex + 0.5) / u_atlas;
    v_color = in_color; v_info = in_info;
    vec3 n = normalize(in_normal); vec3 v = normalize(-in_pos);
    if (in_info.w > 0.5 && dot(n, v) < 0.0) n = -n;
    v_lit = phong(n, v, in_color.rgb);
    v_texel = in_tex;
    // p2-parallax: un-indexed triangles, the corner from the vertex id, the
    // triangle's constants the same on its three vertices (shading_data)
    int k = gl_VertexID % 3;
    v_bary = u_lookup == 1 ? vec3(float(k == 0), float(k == 1), float(k == 2)) : vec3(0.0);
    v_t[0] = in_t0; v_t[1] = in_t1; v_t[2] = in_t2; v_t[3] = in_t3; v_t[4] = in_t4; v_t[5] = in_t5; v_t[6] = in_t6; v_t[7] = in_t7;
}
"""

_FS = """
#version 330
in vec3 v_normal; in vec3 v_view; in vec2 v_tex; in vec4 v_color; in vec4 v_info; in vec3 v_lit;
in vec2 v_texel; in vec3 v_bary; flat in vec4 v_t[8];
uniform int u_mode; uniform int u_lookup; uniform vec3 u_light; uniform vec3 u_lines; uniform vec3 u_lines_up;
uniform sampler2D u_normals; uniform usampler2D u_index; uniform sampler2D u_table; uniform sampler2D u_st;
uniform sampler2D u_env_diffuse; uniform sampler2D u_env_specular; uniform vec2 u_atlas;
out vec4 f_color;
const float PI = 3.14159265358979;
vec3 phong(vec3 n, vec3 v, vec3 albedo) {
    float d = max(dot(n, u_light), 0.0);
    vec3 h = normalize(u_light + v);
    float s = pow(max(dot(n, h), 0.0), 48.0) * step(0.0, dot(n, u_light));
    return albedo * (0.18 + 0.82 * d) + vec3(0.35 * s);
}
vec2 latlong(vec3 d) {
    return vec2(atan(d.y, d.x) / (2.0 * PI) + 0.5, acos(clamp(d.z, -1.0, 1.0)) / PI);
}
// Box-filtered square wave: 1 on the upper half of each period of x, filtered
// over w periods (the pixel's footprint), so a stripe never aliases.
float stripe_box(float x, float w) {
    w = max(w, 1e-6);
    float a = x - 0.5 * w, b = x + 0.5 * w;
    float Fa = floor(a) * 0.5 + max(fract(a) - 0.5, 0.0);
    float Fb = floor(b) * 0.5 + max(fract(b) - 0.5, 0.0);
    return clamp((Fb - Fa) / w, 0.0, 1.0);
}
// Stripes of x (one per unit) at least STRIPE_PX pixels wide: where they would
// be narrower, the period doubles (blended between octaves like a mipmap),
// so stripe width on screen stays within [STRIPE_PX, 2 STRIPE_PX] wherever
// it would fall below it.
const float STRIPE_PX = 3.0;
float stripes(float x, float w) {
    float lod = max(log2(max(w, 1e-9) * 2.0 * STRIPE_PX), 0.0);
    float l0 = floor(lod);
    float s0 = exp2(-l0);
    return mix(stripe_box(x * s0, w * s0), stripe_box(x * s0 * 0.5, w * s0 * 0.5), lod - l0);
}
// The p2-parallax lookup (preview/shading_data.py): Newton steps onto the
// triangle's P2 surface along the view ray, then st interpolated there (P2).
vec3 g0_, g1_, pn_, pd_; float pdn_;
vec2 along_ray(vec3 x) {  // x projected onto the triangle's plane along the ray, as a step of (b0, b1)
    vec3 y = x - dot(x, pn_) / pdn_ * pd_;
    return vec2(dot(g0_, y), dot(g1_, y));
}
vec2 st_at(int k) {  // sample k of the st table (shading_data.st_table)
    return texelFetch(u_st, ivec2(k % ST_TABLE_WIDTH, k / ST_TABLE_WIDTH), 0).xy;
}
vec2 p2_parallax_tex(out vec3 shift) {
    g0_ = v_t[0].xyz; g1_ = vec3(v_t[0].w, v_t[1].xy);
    vec3 c01 = vec3(v_t[1].zw, v_t[2].x), c12 = v_t[2].yzw, c20 = v_t[3].xyz;
    vec2 q2 = vec2(v_t[3].w, v_t[4].x), dq0 = v_t[4].yz, dq1 = vec2(v_t[4].w, v_t[5].x);
    vec2 d01 = v_t[5].yz, d12 = vec2(v_t[5].w, v_t[6].x), d20 = v_t[6].yz;
    vec3 B = v_bary;
    pd_ = normalize(-v_view);
    vec3 nc = cross(g0_, g1_);
    pn_ = dot(nc, nc) > 0.0 ? normalize(nc) : vec3(0.0, 0.0, 1.0);
    pdn_ = dot(pd_, pn_);
    if (abs(pdn_) < 1e-6) pdn_ = pdn_ < 0.0 ? -1e-6 : 1e-6;
    vec3 b = B;
    // a flat triangle (planes: no midpoint offsets) is its own P2 surface
    int steps = dot(c01, c01) + dot(c12, c12) + dot(c20, c20) > 0.0 ? NEWTON_STEPS : 0;
    for (int it = 0; it < steps; ++it) {
        vec3 o = 4.0 * (b.x * b.y * c01 + b.y * b.z * c12 + b.z * b.x * c20);
        vec3 o0 = 4.0 * (b.y * c01 - b.y * c12 + (b.z - b.x) * c20);  // d/db0, with b2 = 1 - b0 - b1
        vec3 o1 = 4.0 * (b.x * c01 + (b.z - b.y) * c12 - b.x * c20);
        vec2 f = b.xy - B.xy + along_ray(o);
        vec2 h0 = along_ray(o0), h1 = along_ray(o1);
        float m00 = 1.0 + h0.x, m01 = h1.x, m10 = h0.y, m11 = 1.0 + h1.y;
        float det = m00 * m11 - m01 * m10;
        if (abs(det) < 1e-12) det = 1e-12;
        vec2 sx = -vec2(m11 * f.x - m01 * f.y, m00 * f.y - m10 * f.x) / det;
        vec3 db = vec3(sx, -sx.x - sx.y);
        // each step stops at the triangle's edge: beyond it (grazing rays)
        // the P2 extrapolation is no surface (flipped lookups)
        vec3 room = mix(vec3(1e30), b / max(-db, vec3(1e-30)), lessThan(db, vec3(0.0)));
        float k = clamp(min(room.x, min(room.y, room.z)), 0.0, 1.0);
        b = max(b + k * db, vec3(0.0));
        b /= b.x + b.y + b.z;
        if (max(abs(db.x), max(abs(db.y), abs(db.z))) * k < NEWTON_DONE) break;  // converged
    }
    shift = b - B;
    // what the triangle interpolates there (P2): atlas texels, or (kind 2)
    // (u, v) in the cells of its patch's st table, read bilinearly
    vec2 q = q2 + dq0 * b.x + dq1 * b.y + 4.0 * (b.x * b.y * d01 + b.y * b.z * d12 + b.z * b.x * d20);
    vec2 st;
    if (v_t[6].w > 1.5) {
        int nv = int(v_t[7].z);
        vec2 hi = vec2(v_t[7].y - 1.0, v_t[7].z - 1.0);
        q = clamp(q, vec2(0.0), hi);
        vec2 a = min(floor(q), hi - 1.0);
        vec2 fr = q - a;
        int k0 = int(v_t[7].x) * ST_TABLE_WIDTH + int(v_t[7].w) + int(a.x) * nv + int(a.y);
        st = mix(mix(st_at(k0), st_at(k0 + 1), fr.y), mix(st_at(k0 + nv), st_at(k0 + nv + 1), fr.y), fr.x);
    } else st = clamp(q, v_t[7].xy, v_t[7].zw);
    return (st + 0.5) / u_atlas;  // either way in the patch's texel-centre box: never the gutter or a neighbour
}
void main() {
    vec3 v = normalize(v_view);
    bool two_sided = v_info.w > 0.5;
    if (u_mode == 13) { f_color = gl_FrontFacing ? vec4(0.0, 1.0, 0.0, 1.0) : vec4(1.0, 0.0, 0.0, 1.0); return; }
    if (u_mode == 12) { f_color = vec4(v_info.x, v_info.y, v_info.z, 1.0); return; }
    if (u_mode == 0) { f_color = vec4(v_lit, 1.0); return; }
    vec3 n;
    if (u_mode == 10) n = normalize(v_normal);
    else if (u_mode == 2) {
        ivec2 t = ivec2(floor(v_tex * u_atlas));
        uint k = texelFetch(u_index, t, 0).r;
        n = texelFetch(u_table, ivec2(int(k % 128u), int(k / 128u)), 0).xyz;
    } else if (u_lookup == 1) {
        // derivatives here: control flow so far depends on uniforms only
        vec3 bx = dFdx(v_bary), by = dFdy(v_bary), nx = dFdx(v_normal), ny = dFdy(v_normal);
        vec3 shift;
        vec2 tex = p2_parallax_tex(shift);
        if (v_t[6].w > 0.5 && v_t[6].w < 1.5) {
            // the vertex normals interpolated at the shifted point: the normal
            // is linear in the barycentrics, its change from their screen derivatives
            float det = bx.x * by.y - by.x * bx.y;
            vec2 ab = abs(det) > 1e-30 ? vec2(shift.x * by.y - by.x * shift.y, bx.x * shift.y - shift.x * bx.y) / det
                                       : vec2(0.0);
            n = normalize(v_normal + ab.x * nx + ab.y * ny);
        } else n = normalize(texture(u_normals, tex).xyz);
    } else n = normalize(texture(u_normals, v_tex).xyz);
    if (two_sided && !gl_FrontFacing) n = -n;
    if (u_mode == 10 || u_mode == 11) { f_color = vec4(n, 1.0); return; }
    vec3 albedo = v_color.rgb;
    if (u_mode == 1 || u_mode == 2) { f_color = vec4(phong(n, v, albedo), 1.0); return; }
    if (u_mode == 3) {
        vec3 r = reflect(-v, n);
        vec3 diff = texture(u_env_diffuse, latlong(n)).rgb;
        vec3 spec = texture(u_env_specular, latlong(r)).rgb;
        vec3 c = albedo * diff + 0.45 * spec;
        f_color = vec4(c / (1.0 + c), 1.0);  // Reinhard: HDR environments stay in range
        return;
    }
    if (u_mode == 4) {
        float k = dot(n, u_light) * 10.0;
        float band = stripes(k, fwidth(k));
        f_color = vec4(mix(vec3(0.08), albedo * 0.5 + 0.5, band), 1.0);
        return;
    }
    // reflection lines: light tubes parallel to u_lines, stacked along u_lines_up
    vec3 r = reflect(-v, n);
    vec3 side = cross(u_lines, u_lines_up);
    float y = dot(r, u_lines_up), x = dot(r, side);
    float a = atan(y, x) * 12.0 / PI;
    // the angle's footprint from the derivatives of its arguments (fwidth(a)
    // itself jumps by 24 periods across atan's branch cut)
    float q = max(x * x + y * y, 1e-12);
    float w = (abs(x * dFdx(y) - y * dFdx(x)) + abs(x * dFdy(y) - y * dFdy(x))) / q * 12.0 / PI;
    float line = stripes(a, w);
    f_color = vec4(mix(vec3(0.05), vec3(0.95), line), 1.0);
}
"""


def studio_environment(width: int = 128) -> np.ndarray:
    """A built-in latitude-longitude HDR environment: sky gradient, floor,
    a key softbox and a rim light (z up)."""
    h = width // 2
    th = (np.arange(h) + 0.5) / h * np.pi
    ph = ((np.arange(width) + 0.5) / width - 0.5) * 2 * np.pi
    TH, PH = np.meshgrid(th, ph, indexing="ij")
    d = np.stack([np.sin(TH) * np.cos(PH), np.sin(TH) * np.sin(PH), np.cos(TH)], -1)
    z = d[..., 2:3]
    sky = np.where(z > 0, (1 - z) * np.array([0.55, 0.6, 0.7]) + z * np.array([0.25, 0.35, 0.6]),
                   np.array([0.18, 0.16, 0.14]) * (1 + z))
    key = np.array([0.4, -0.6, 0.7]) / np.linalg.norm([0.4, -0.6, 0.7])
    rim = np.array([-0.7, 0.5, 0.3]) / np.linalg.norm([-0.7, 0.5, 0.3])
    sky = sky + 12.0 * (d @ key > 0.97)[..., None] + 4.0 * (d @ rim > 0.985)[..., None]
    return sky.astype(np.float32)


def load_environment(path) -> np.ndarray:
    """An RGB latitude-longitude environment from an OpenEXR file."""
    import OpenEXR

    try:
        with OpenEXR.File(str(path)) as f:
            ch = f.channels()
            if "RGB" in ch:
                img = np.asarray(ch["RGB"].pixels, dtype=np.float32)
            elif all(c in ch for c in "RGB"):
                img = np.stack([np.asarray(ch[c].pixels, dtype=np.float32) for c in "RGB"], -1)
            else:
                raise ValueError(f"no RGB channels (has {', '.join(sorted(ch))})")
    except FileNotFoundError:
        raise BadInputError(f"{path}: no such environment file") from None
    except Exception as exc:  # OpenEXR raises plain exceptions for damaged files
        raise BadInputError(f"{path}: not a readable OpenEXR environment ({exc})") from None
    if img.ndim != 3 or img.shape[2] != 3 or img.shape[1] < 4 or img.shape[0] < 2:
        raise BadInputError(f"{path}: the environment must be an RGB latitude-longitude image")
    return np.nan_to_num(img, nan=0.0, posinf=0.0, neginf=0.0)


def prefilter(env: np.ndarray, exponent: float, out_width: int = 64, in_width: int = 128) -> np.ndarray:
    """Convolve a latitude-longitude environment with a normalized cos^n lobe
    (n=1: diffuse irradiance / pi; n=64: Phong specular)."""
    h, w = env.shape[:2]
    # box-downsample the input to in_width x in_width/2 (area weighted)
    iw, ih = min(in_width, w), min(in_width // 2, h)
    ys = (np.arange(h) * ih // h)
    xs = (np.arange(w) * iw // w)
    acc = np.zeros((ih, iw, 3))
    np.add.at(acc, (ys[:, None], xs[None, :]), env)
    cnt = np.zeros((ih, iw))
    np.add.at(cnt, (ys[:, None], xs[None, :]), 1)
    src = acc / np.maximum(cnt, 1)[..., None]

    def dirs(W, H):
        th = (np.arange(H) + 0.5) / H * np.pi
        ph = ((np.arange(W) + 0.5) / W - 0.5) * 2 * np.pi
        TH, PH = np.meshgrid(th, ph, indexing="ij")
        return np.stack([np.sin(TH) * np.cos(PH), np.sin(TH) * np.sin(PH), np.cos(TH)], -1), np.sin(TH)

    di, sin_i = dirs(iw, ih)
    do, _ = dirs(out_width, out_width // 2)
    wi = (sin_i * (2 * np.pi / iw) * (np.pi / ih)).ravel().astype(np.float32)
    K = np.maximum(do.reshape(-1, 3).astype(np.float32) @ di.reshape(-1, 3).T.astype(np.float32), 0) ** exponent
    K *= wi[None, :]
    out = (K @ src.reshape(-1, 3).astype(np.float32)) / np.maximum(K.sum(1, keepdims=True), 1e-20)
    return out.reshape(out_width // 2, out_width, 3).astype(np.float32)


class Renderer:
    """A headless moderngl context with the scene's atlas textures."""

    def __init__(self, scene, env: np.ndarray | None = None, ctx=None, samples: int = 4,
                 lookup: str = "p2-parallax"):
        import moderngl

        if lookup not in LOOKUPS:
            raise OptionsError(f"preview: the normal-map lookup must be one of {', '.join(LOOKUPS)}, got {lookup!r}")
        self.lookup = lookup

        if ctx is None:
            try:
                ctx = moderngl.create_standalone_context(backend="egl", require=330)
            except Exception as exc:
                raise RenderError(f"preview: no headless OpenGL (EGL) context: {exc}; "
                                  "install libegl1 libegl-mesa0 libgl1 libgl1-mesa-dri") from None
            self._own_ctx = True
        else:
            self._own_ctx = False  # a window's context: its owner releases it
        self.ctx = ctx
        if not (isinstance(samples, int) and 0 <= samples <= 64):
            raise OptionsError(f"preview: --msaa must be a sample count 0..64, got {samples!r}")
        # 0 or 1: no multisampling; above the context's limit: its limit
        self.samples = 0 if samples <= 1 else min(samples, max(int(ctx.max_samples), 0))
        if self.samples <= 1:
            self.samples = 0
        from .shading_data import NEWTON_DONE, NEWTON_STEPS, TABLE_WIDTH

        fs = _FS.replace("#version 330\n", f"#version 330\n#define NEWTON_STEPS {NEWTON_STEPS}\n"
                         f"#define NEWTON_DONE {NEWTON_DONE!r}\n#define ST_TABLE_WIDTH {TABLE_WIDTH}\n", 1)
        self.prog = ctx.program(vertex_shader=_VS, fragment_shader=fs)
        AH, AW = scene.atlas_normals.shape[:2]
        self.atlas_size = (float(max(AW, 1)), float(max(AH, 1)))
        N = np.ascontiguousarray(scene.atlas_normals if AH else np.zeros((1, 1, 3), np.float16))
        self.t_normals = ctx.texture((N.shape[1], N.shape[0]), 3, N.astype(np.float16).tobytes(), dtype="f2")
        self.t_normals.filter = (moderngl.LINEAR, moderngl.LINEAR)
        self.t_normals.repeat_x = self.t_normals.repeat_y = False
        I = np.ascontiguousarray(scene.index_map if AH else np.zeros((1, 1), np.uint16))
        self.t_index = ctx.texture((I.shape[1], I.shape[0]), 1, I.astype(np.uint16).tobytes(), dtype="u2")
        self.t_index.filter = (moderngl.NEAREST, moderngl.NEAREST)
        T = np.zeros((64, 128, 3), np.float32)
        T.reshape(-1, 3)[:len(scene.table)] = scene.table[:8192]
        self.t_table = ctx.texture((128, 64), 3, T.tobytes(), dtype="f4")
        self.t_table.filter = (moderngl.NEAREST, moderngl.NEAREST)
        env = studio_environment() if env is None else env
        self.t_env = []
        for n in (1.0, 64.0):
            E = np.ascontiguousarray(prefilter(env, n))
            t = ctx.texture((E.shape[1], E.shape[0]), 3, E.tobytes(), dtype="f4")
            t.filter = (moderngl.LINEAR, moderngl.LINEAR)
            self.t_env.append(t)
        self.scene = scene
        self._fbo = {}
        self._blocks = {}  # patch -> (mesh, positions, attributes): see vertex_arrays
        self._tri_blocks = {}  # patch -> (mesh, corner positions, attributes): see triangle_arrays
        self._kernels = None  # the patches as the CSR kernels take them (geometry, texture), when first needed
        self._rect = scene.patches["atlas_rect"].astype(np.float64)
        from .shading_data import fitting_st_table

        # t(u, v) of every patch, for the p2-parallax lookup only (laptop case: 4.5 MB, 0.16 s)
        self._st_table = fitting_st_table(scene.patches, self._rect if lookup == "p2-parallax" else self._rect[:0],
                                          int(ctx.info.get("GL_MAX_TEXTURE_SIZE", 16384)))
        self._st_table_whole = len(self._st_table.offset) == len(self._rect)
        S = np.ascontiguousarray(self._st_table.values)
        self.t_st = ctx.texture((S.shape[1], S.shape[0]), 2, S.tobytes(), dtype="f4")
        self.t_st.filter = (moderngl.NEAREST, moderngl.NEAREST)

    def _target(self, w, h, float_out, samples=0):
        key = (w, h, float_out, samples)
        if key not in self._fbo:
            ctx = self.ctx
            if samples:
                col = ctx.renderbuffer((w, h), 4, samples=samples, dtype="f4" if float_out else "f1")
                depth = ctx.depth_renderbuffer((w, h), samples=samples)
            else:
                col = ctx.texture((w, h), 4, dtype="f4") if float_out else ctx.renderbuffer((w, h), 4)
                depth = ctx.depth_renderbuffer((w, h))
            self._fbo[key] = ctx.framebuffer(color_attachments=[col], depth_attachment=depth)
        return self._fbo[key]

    def _block(self, i, m):
        """Patch i's vertex block: float64 positions, and its other 13
        attributes in float32; kept while the patch keeps that mesh."""
        hit = self._blocks.get(i)
        if hit is not None and hit[0] is m:
            return hit[1], hit[2]
        s = self.scene
        x0, y0, W, H = self._rect[i]
        n = len(m.xyz)
        attrs = np.empty((n, 13), np.float32)
        attrs[:, 0:3] = m.normal
        attrs[:, 3] = x0 + m.st[:, 0] * (W - 1)
        attrs[:, 4] = y0 + m.st[:, 1] * (H - 1)
        attrs[:, 5:9] = s.patch_rgba[i]
        attrs[:, 9] = float(i)
        attrs[:, 10:12] = m.uv
        attrs[:, 12] = float(s.two_sided[i])
        self._blocks[i] = (m, np.asarray(m.xyz, np.float64), attrs)
        return self._blocks[i][1], attrs

    def vertex_arrays(self, meshes: dict, eye) -> np.ndarray:
        """Interleaved float32 vertex data of the meshes (eye-relative) and int32 indices.

        Per-patch blocks are cached by mesh (an orbit keeps most meshes from
        frame to frame); only the eye subtraction and the concatenation run
        every frame."""
        keep = [i for i in sorted(meshes) if len(meshes[i].triangles)]
        if not keep:
            return np.zeros((0, 16), np.float32), np.zeros((0, 3), np.int32)
        blocks = [self._block(i, meshes[i]) for i in keep]
        sizes = np.array([len(b[0]) for b in blocks], np.int64)
        base = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        out = np.empty((int(sizes.sum()), 16), np.float32)
        out[:, :3] = np.concatenate([b[0] for b in blocks]) - np.asarray(eye, float)
        out[:, 3:] = np.concatenate([b[1] for b in blocks])
        idx = np.concatenate([meshes[i].triangles.astype(np.int64) + b for i, b in zip(keep, base)])
        return out, idx.astype(np.int32)

    def _tri_blocks_of(self, meshes: dict, ids: list) -> None:
        """Patches ``ids``' un-indexed blocks for the p2-parallax lookup: each
        triangle's 3 corners (float64 positions) with the 13 attributes of
        ``_block`` and the triangle's ``shading_data.N_CONST`` constants
        (float32), the constants of all these meshes computed together
        (``shading_data.batch``); kept while the patch keeps that mesh."""
        from . import shading_data as S

        s = self.scene
        if self._kernels is None:
            self._kernels = (s.patches.kernel_arrays(), s.patches.kernel_arrays(texture=True))
        b, toff = S.batch(*self._kernels, [(i, i, meshes[i]) for i in ids], s.patches.surface)
        mids = S.midpoints(b)
        use = (S.closer_by_table(b, mids, self._st_table, self._rect) if self._st_table_whole
               else np.zeros(b.T, bool))
        const = S.constants(b, mids, self._st_table, self._rect, use)
        vertex = S.vertex_normals_good(b, mids.uv, np.asarray(s.patches["sae_deg"], np.float64)[b.scene_patch])
        const[:, 27] = np.where(vertex, 1.0, const[:, 27])
        for g, i in enumerate(ids):
            m = meshes[i]
            pos, attrs = self._block(i, m)
            tri = np.asarray(m.triangles, dtype=np.int64).ravel()
            out = np.empty((len(tri), 13 + S.N_CONST), np.float32)
            out[:, :13] = attrs[tri]
            out[:, 13:] = np.repeat(const[toff[g]:toff[g + 1]], 3, axis=0)
            self._tri_blocks[i] = (m, pos[tri], out)

    def triangle_arrays(self, meshes: dict, eye) -> np.ndarray:
        """Un-indexed float32 vertex data of the meshes (eye-relative), three
        vertices per triangle, with the per-triangle constants of the
        p2-parallax lookup (``shading_data``); cached per mesh as
        ``vertex_arrays``' blocks."""
        from .shading_data import N_CONST

        keep = [i for i in sorted(meshes) if len(meshes[i].triangles)]
        if not keep:
            return np.zeros((0, 16 + N_CONST), np.float32)
        stale = [i for i in keep if self._tri_blocks.get(i, (None,))[0] is not meshes[i]]
        if stale:
            self._tri_blocks_of(meshes, stale)
        blocks = [self._tri_blocks[i][1:] for i in keep]
        out = np.empty((sum(len(b[0]) for b in blocks), 16 + N_CONST), np.float32)
        out[:, :3] = np.concatenate([b[0] for b in blocks]) - np.asarray(eye, float)
        out[:, 3:] = np.concatenate([b[1] for b in blocks])
        return out

    def draw(self, meshes: dict, cam, mode: str = "normalmap", background=(0.0, 0.0, 0.0, 0.0),
             msaa: bool | None = None):
        """Draw a frame; returns the framebuffer that holds it (resolved when
        multisampled), for ``render`` to read or a window to blit.

        msaa: None multisamples the shading modes and never the measurement
        buffers (FLOAT_MODES, ``facing``): an id or normal averaged over an
        edge is no patch's and no normal's. True / False force it (True is a
        no-op on a context without multisampling)."""
        if mode not in _MODE:
            raise ValueError(f"unknown shading {mode!r}")
        float_out = mode in FLOAT_MODES
        if msaa is None:
            msaa = mode in SHADINGS
        samples = self.samples if msaa else 0
        fbo = self._target(cam.width, cam.height, float_out, samples)
        self._draw_into(fbo, meshes, cam, mode, background)
        if not samples:
            return fbo
        out = self._target(cam.width, cam.height, float_out, 0)
        self.ctx.copy_framebuffer(out, fbo)  # the resolve
        return out

    def render(self, meshes: dict, cam, mode: str = "normalmap", background=(0.0, 0.0, 0.0, 0.0),
               msaa: bool | None = None) -> np.ndarray:
        """(H, W, 4) image, top row first: uint8 for shading modes, float32 for FLOAT_MODES."""
        fbo = self.draw(meshes, cam, mode, background, msaa)
        if mode in FLOAT_MODES:
            data = fbo.color_attachments[0].read()
            img = np.frombuffer(data, np.float32).reshape(cam.height, cam.width, 4)
        else:
            img = np.frombuffer(fbo.read(components=4), np.uint8).reshape(cam.height, cam.width, 4)
        return np.ascontiguousarray(img[::-1])

    def _draw_into(self, fbo, meshes, cam, mode, background):
        ctx = self.ctx
        fbo.use()
        ctx.viewport = (0, 0, cam.width, cam.height)
        ctx.enable(ctx.DEPTH_TEST)
        ctx.disable(ctx.CULL_FACE)
        fbo.clear(*background, depth=1.0)
        p2 = self.lookup == "p2-parallax" and mode in _LOOKUP_MODES
        if p2:
            verts = self.triangle_arrays(meshes, cam.eye)
            tris = None
            n_draw = len(verts)
        else:
            verts, tris = self.vertex_arrays(meshes, cam.eye)
            n_draw = len(tris)
        if n_draw:
            V = cam.view_matrix().copy()
            V[:3, 3] = 0.0  # positions are eye-relative
            mvp = (cam.projection() @ V).astype(np.float32)
            p = self.prog
            p["u_mvp"].write(mvp.T.tobytes())
            R, U, F = cam.basis()
            light = -F + 0.6 * U - 0.4 * R
            _set(p, "u_light", tuple(light / np.linalg.norm(light)))
            _set(p, "u_mode", _MODE[mode])
            _set(p, "u_atlas", self.atlas_size)
            _set(p, "u_lookup", 1 if p2 else 0)
            _set(p, "u_lines", tuple(R))
            _set(p, "u_lines_up", tuple(U))
            for unit, (name, tex) in enumerate((("u_normals", self.t_normals), ("u_index", self.t_index),
                                                ("u_table", self.t_table), ("u_env_diffuse", self.t_env[0]),
                                                ("u_env_specular", self.t_env[1]), ("u_st", self.t_st))):
                tex.use(unit)
                _set(p, name, unit)
            vbo = ctx.buffer(verts.tobytes())
            if p2:
                ibo = None
                vao = ctx.vertex_array(p, [(vbo, "3f 3f 2f 4f 4f 4f 4f 4f 4f 4f 4f 4f 4f", "in_pos", "in_normal", "in_tex",
                                            "in_color", "in_info", *(f"in_t{k}" for k in range(8)))],
                                       skip_errors=True)
            else:
                ibo = ctx.buffer(tris.tobytes())
                vao = ctx.vertex_array(p, [(vbo, "3f 3f 2f 4f 4f", "in_pos", "in_normal", "in_tex", "in_color",
                                            "in_info")],
                                       index_buffer=ibo, index_element_size=4, skip_errors=True)
            vao.render()
            ctx.finish()
            vao.release()
            vbo.release()
            if ibo is not None:
                ibo.release()

    def release(self):
        for fbo in self._fbo.values():
            fbo.release()
        self._fbo.clear()
        if self._own_ctx:
            self.ctx.release()


def _set(prog, name, value):
    if name in prog:  # the compiler drops uniforms a mode does not use
        prog[name].value = value
