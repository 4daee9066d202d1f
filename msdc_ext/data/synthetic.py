"""Procedural stereo pairs with exact, occlusion-correct ground truth: the data MSDC-Net trains on here.

A scene is a stack of layers, each defined in the left camera's image coordinates by
- a disparity field d(x, y): a slanted plane, optionally curved (quadratic bowl or ripple);
  |dd/dx| < 1 keeps every surface a monotonic map between the views, so it cannot fold;
- a support mask: the whole frame (background), a ground plane below a horizon, or an object
  (ellipse, rotated rectangle, convex polygon, noise blob, a thin bar, or a lattice of bars);
- a texture fixed to the surface: multi-octave procedural noise, a crop of one of scikit-image's
  sample photographs (never the Middlebury Motorcycle pair, which is for evaluation), a nearly
  flat colour (untextured), or a repetitive pattern (stripes, checks, dots).

Object disparities are drawn with a density that rises towards max_disp, so that the near end of
the range, where a network's range gap shows, holds as many labelled pixels as the far end.

The left view shows, at every pixel, the layer with the largest disparity there (a z-buffer). A
right pixel x' sees the surface point x with x - d(x, y) = x', found per layer by fixed-point
iteration, and again the nearest layer wins. Both views sample the same continuous texture at the
same surface point, so the disparity is exact and sub-pixel. A left pixel is occluded when, at its
match x - d in the right view, another layer is nearer; it is out of frame when x - d < 0.
With ``photometric`` on, the views also differ the way real cameras do: some surfaces carry a
specular highlight that moves between the views and a per-view shading gain, and each view gets
its own gain, gamma, blur and signal-dependent sensor noise.
"""
import math
import operator
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..runtime import upload

__all__ = ["SyntheticConfig", "check_seed", "render_stereo_pair", "render_stereo_pairs", "draw_scene", "render_scenes",
           "DrawnScene", "NATURAL_TEXTURES"]

# scikit-image's bundled photographs used as textures. The stereo_motorcycle pair is excluded: it
# is the evaluation set.
NATURAL_TEXTURES = (
    "astronaut", "brick", "camera", "cell", "chelsea", "clock", "coffee", "coins", "grass", "gravel",
    "hubble_deep_field", "immunohistochemistry", "moon", "page", "rocket", "text",
)
_natural_cache = {}


@dataclass
class SyntheticConfig:
    height: int = 256
    width: int = 512
    max_disp: int = 192
    objects: tuple = (3, 9)  # inclusive range of foreground objects
    thin_prob: float = 0.25  # share of the objects that are thin bars or lattices of bars
    near_bias: float = 1.6  # object disparities have a density rising as d ** (near_bias - 1)
    # texture kinds; procedural noise takes the rest
    natural_texture_prob: float = 0.45
    flat_texture_prob: float = 0.1
    repetitive_texture_prob: float = 0.15
    curved_prob: float = 0.4
    ground_plane_prob: float = 0.5
    specular_prob: float = 0.3  # surfaces with a highlight that moves between the views
    photometric: bool = True  # the view-dependent effects: highlights, shading, gain, gamma, noise, blur

    def __post_init__(self):
        if self.height < 8 or self.width < 8:
            raise ValueError(f"height and width must be at least 8, got {self.width}x{self.height} (WxH)")
        if self.max_disp < 2:
            raise ValueError(f"max_disp must be at least 2, got {self.max_disp}")
        if not (0 <= self.objects[0] <= self.objects[1] <= 64):
            raise ValueError(f"objects must be a (min, max) range with 0 <= min <= max <= 64, got {self.objects}")
        textures = self.natural_texture_prob + self.flat_texture_prob + self.repetitive_texture_prob
        probabilities = (self.thin_prob, self.natural_texture_prob, self.flat_texture_prob,
                         self.repetitive_texture_prob, self.curved_prob, self.ground_plane_prob, self.specular_prob)
        if not all(0 <= p <= 1 for p in probabilities) or textures > 1:
            raise ValueError("the *_prob fields must lie in [0, 1], and the texture ones must sum to at most 1")
        if self.near_bias <= 0:
            raise ValueError(f"near_bias must be positive, got {self.near_bias}")


def _uniform(g, lo, hi):
    return lo + (hi - lo) * torch.rand((), generator=g).item()


def _natural_texture(name, device="cpu"):
    key = (name, str(device))
    if key not in _natural_cache:
        import skimage.data

        image = torch.from_numpy(getattr(skimage.data, name)()).float() / 255.0
        image = image[..., None].expand(*image.shape, 3) if image.ndim == 2 else image[..., :3]
        _natural_cache[key] = image.permute(2, 0, 1).contiguous().to(device)
    return _natural_cache[key]


# A texture is drawn and painted apart: the draws take the per-seed generator's numbers in a fixed order (on the
# CPU, cheap), the painting turns them into the [3, h, w] image on any device. render_stereo_pair paints at once.
_TEXTURE_SIZE = (144, 288)


class _TextureRecipe:
    """A texture's kind and random draws; `shape` is its [3, h, w] before it is painted."""

    def __init__(self, kind, draws, shape):
        self.kind, self.draws, self.shape = kind, draws, shape

    def paint(self, device="cpu"):
        if self.kind == "natural":
            return _natural_texture(self.draws, device)
        return _PAINTERS[self.kind]([self.draws], *self.shape[1:], device)[0]


def _draw_noise(g, height, width):
    """Multi-octave value noise, coloured by a random 3x3 mix; sometimes with stripes."""
    grids, amplitudes = [], []
    amplitude, cells = 1.0, _uniform(g, 2, 8)
    for _ in range(5):
        grids.append(torch.rand(1, 3, max(2, int(cells * height / width)), max(2, int(cells)), generator=g))
        amplitudes.append(amplitude)
        amplitude *= _uniform(g, 0.45, 0.75)
        cells *= 2
    stripes = (_uniform(g, 4, 40), _uniform(g, 0, math.pi)) if torch.rand((), generator=g).item() < 0.25 else None
    mix = torch.rand(3, 3, generator=g) + torch.eye(3) * _uniform(g, 0, 2)
    return grids, amplitudes, stripes, mix


# The painters paint T textures of one kind at once, [T, 3, h, w], from T draws (tensors or numpy arrays).
def _stack(arrays, device):
    return upload(torch.stack([torch.as_tensor(array) for array in arrays]), device)


def _per_texture(values, device):
    """Python numbers, one a texture (or an image), as float32 [T, 1, 1, 1]."""
    return upload(torch.tensor(values, dtype=torch.float32), device).view(-1, 1, 1, 1)


def _upsample_bilinear(grids, height, width, device):
    """F.interpolate(grid, size=(height, width), mode="bilinear", align_corners=False) of each grid [1, C, h, w] (of
    sizes of their own), [T, C, height, width]: one call for each size, which gives each grid what a call for it
    alone gives."""
    by_size = {}
    for i, grid in enumerate(grids):
        by_size.setdefault(tuple(grid.shape), []).append(i)
    out = torch.empty(len(grids), grids[0].shape[1], height, width, device=device)
    for indices in by_size.values():
        same = upload(torch.cat([torch.as_tensor(grids[i]) for i in indices]), device)
        up = F.interpolate(same, size=(height, width), mode="bilinear", align_corners=False)
        out.index_copy_(0, upload(torch.tensor(indices), device), up)
    return out


def _paint_noise(draws, height, width, device):
    T = len(draws)
    octaves = torch.zeros(T, 3, height, width, device=device)
    for octave in range(len(draws[0][0])):
        octaves += _per_texture([d[1][octave] for d in draws], device) * _upsample_bilinear(
            [d[0][octave] for d in draws], height, width, device)
    stripes = [d[2] for d in draws]
    if any(stripe is not None for stripe in stripes):
        period = _per_texture([stripe[0] if stripe else 1.0 for stripe in stripes], device)
        cos, sin = (_per_texture([f(stripe[1]) if stripe else 0.0 for stripe in stripes], device)
                    for f in (math.cos, math.sin))
        y, x = torch.meshgrid(torch.arange(height, dtype=torch.float32, device=device),
                              torch.arange(width, dtype=torch.float32, device=device), indexing="ij")
        striped = _per_texture([stripe is not None for stripe in stripes], device) > 0
        octaves += torch.where(striped, torch.sin((x * cos + y * sin) * 2 * math.pi / period), 0.0)
    texture = torch.einsum("tij,tjhw->tihw", _stack([d[3] for d in draws], device), octaves)
    low, high = texture.amin((1, 2, 3), keepdim=True), texture.amax((1, 2, 3), keepdim=True)
    return (texture - low) / (high - low + 1e-6)


def _draw_flat(g, height, width):
    """A nearly uniform colour with a faint large-scale gradient: the untextured walls and sky
    where only the context can tell the disparity."""
    colour = torch.rand(3, 1, 1, generator=g) * 0.8 + 0.1
    slope = (torch.rand(2, generator=g) * 2 - 1) * 0.05
    return colour, slope, torch.rand(1, 1, 4, 8, generator=g)


def _paint_flat(draws, height, width, device):
    colour, slope = _stack([d[0] for d in draws], device), _stack([d[1] for d in draws], device).view(-1, 2, 1, 1, 1)
    grids = _stack([d[2] for d in draws], device)[:, 0]
    y, x = torch.meshgrid(torch.linspace(-1, 1, height, device=device), torch.linspace(-1, 1, width, device=device),
                          indexing="ij")
    faint = 0.01 * F.interpolate(grids, size=(height, width), mode="bilinear", align_corners=False)
    return (colour + slope[:, 0] * x + slope[:, 1] * y + faint).clamp(0, 1)


def _draw_repetitive(g, height, width):
    """A periodic pattern (stripes, checks or dots, 6-24 texels a period, with soft edges so that
    it stays band-limited) in two random colours: repeated structures whose matching cost has
    many minima."""
    angle, period, sharpness = _uniform(g, 0, math.pi), _uniform(g, 6, 24), _uniform(g, 2, 6)
    kind = int(torch.randint(3, (), generator=g))
    return angle, period, sharpness, kind, torch.rand(3, 1, 1, generator=g), torch.rand(3, 1, 1, generator=g)


def _paint_repetitive(draws, height, width, device):
    cos, sin = (_per_texture([f(d[0]) for d in draws], device) for f in (math.cos, math.sin))
    period, sharpness, kind = (_per_texture([d[i] for d in draws], device) for i in (1, 2, 3))
    a, b = _stack([d[4] for d in draws], device), _stack([d[5] for d in draws], device)
    y, x = torch.meshgrid(torch.arange(height, dtype=torch.float32, device=device),
                          torch.arange(width, dtype=torch.float32, device=device), indexing="ij")
    u = 2 * math.pi * (x * cos + y * sin) / period
    v = 2 * math.pi * (-x * sin + y * cos) / period
    wave = torch.where(kind == 0, torch.sin(u), torch.where(kind == 1, torch.sin(u) * torch.sin(v),
                                                            torch.cos(u) + torch.cos(v) - 1))
    pattern = torch.sigmoid(sharpness * wave)
    return a + (b - a) * pattern


_PAINTERS = {"noise": _paint_noise, "flat": _paint_flat, "repetitive": _paint_repetitive}
_DRAWS = {"noise": _draw_noise, "flat": _draw_flat, "repetitive": _draw_repetitive}


class _Layer:
    """One surface: disparity field, support mask and texture, all functions of left-view (x, y)."""

    def __init__(self, g, config, kind, disparity_range, texture):
        W, H = config.width, config.height
        self.kind, self.texture = kind, texture
        self.cx, self.cy = _uniform(g, 0, W), _uniform(g, 0, H)
        self.rx, self.ry = _uniform(g, 0.04, 0.25) * W, _uniform(g, 0.06, 0.4) * H
        if kind == "bar":  # a pole, wire or branch: long, and 1.5-8 px across
            self.rx, self.ry = _uniform(g, 0.1, 0.45) * max(W, H), _uniform(g, 0.75, 4.0)
        self.angle = _uniform(g, 0, math.pi)
        lo, hi = disparity_range
        self.d0 = _uniform(g, lo, hi)
        # Slants bounded (|gx| <= 0.3, curvature terms <= 0.3, so |dd/dx| <= 0.6 < 1) and the layer
        # stays near its disparity range.
        extent = W if kind in ("background", "ground") else 2 * self.rx
        self.gx = _uniform(g, -1, 1) * min(0.3, 0.5 * (hi - lo + 1) / extent)
        self.gy = _uniform(g, -1, 1) * min(0.3, 0.5 * (hi - lo + 1) / H)
        if kind == "ground":  # nearer towards the bottom of the image
            self.horizon = _uniform(g, 0.35, 0.7) * H
            self.gy = _uniform(g, 0.1, 0.6) * (config.max_disp * 0.9 - self.d0) / max(1.0, H - self.horizon)
            self.cy = self.horizon
        if kind == "background":  # lifted so that its slant does not take the frame's corners below lo
            corner = abs(self.gx) * max(self.cx, W - self.cx) + abs(self.gy) * max(self.cy, H - self.cy)
            self.d0 = max(self.d0, lo + corner)
        self.curve = None
        if torch.rand((), generator=g).item() < config.curved_prob:
            if torch.rand((), generator=g).item() < 0.5:  # bowl/dome: max slope 2 * k * extent / 2 <= 0.3
                self.curve = ("bowl", _uniform(g, -1, 1) * 0.3 / max(extent, 1.0))
            else:  # ripple: max slope amplitude * 2 pi / period <= 0.3
                period = _uniform(g, 0.2, 1.0) * extent + 8
                self.curve = ("ripple", _uniform(g, 0.1, 1) * 0.3 * period / (2 * math.pi), period,
                              _uniform(g, 0, 2 * math.pi))
        self.max_disp = config.max_disp
        if kind == "polygon":
            sides = int(_uniform(g, 3, 8))
            self.normals = torch.sort(torch.rand(sides, generator=g) * 2 * math.pi).values
            self.offsets = torch.rand(sides, generator=g) * 0.5 + 0.5
        if kind == "blob":
            self.blob = torch.rand(1, 1, 6, 6, generator=g)
        if kind == "lattice":  # a fence or grille: bars whose gaps show what lies behind
            self.period = _uniform(g, 8, 40)
            self.bar_width = _uniform(g, 1.5, 0.5 * self.period)
            self.crossed = torch.rand((), generator=g).item() < 0.5
        self.tex_scale = _uniform(g, 0.4, 1.6)
        self.tex_offset = (_uniform(g, 0, texture.shape[2]), _uniform(g, 0, texture.shape[1]))
        # View-dependent appearance, drawn always (so `photometric` changes no geometry) and
        # applied only with it: a shading gain per view, and a highlight that sits at another
        # surface point in each view, as a specular reflection does.
        self.view_effects = config.photometric
        self.gains = (_uniform(g, 0.92, 1.08), _uniform(g, 0.92, 1.08))
        self.highlight = (_uniform(g, 0, W), _uniform(g, 0, H), _uniform(g, 4, 0.15 * W), _uniform(g, 0.2, 0.7),
                          _uniform(g, -0.05, 0.05) * W)
        self.specular = torch.rand((), generator=g).item() < config.specular_prob

    def left_extent(self, height, width):
        """(x0, x1, y0, y1): a box of left-view coordinates outside which the mask is empty. It is
        not clipped to the frame: an object beyond the left image's right edge can still be seen in
        the right view, shifted left by its disparity."""
        if self.kind in ("background", "ground"):
            return 0.0, float(width), 0.0, float(height)
        c, s = abs(math.cos(self.angle)), abs(math.sin(self.angle))
        half_w, half_h = 1.2 * (self.rx * c + self.ry * s), 1.2 * (self.rx * s + self.ry * c)
        return self.cx - half_w, self.cx + half_w + 1, self.cy - half_h, self.cy + half_h + 1

    def left_box(self, height, width):
        """(rows, cols) slices of the left view outside which the mask is empty."""
        x0, x1, y0, y1 = self.left_extent(height, width)
        rows = slice(max(0, int(math.floor(y0))), max(0, min(height, int(math.ceil(y1)) + 1)))
        cols = slice(max(0, int(math.floor(x0))), max(0, min(width, int(math.ceil(x1)) + 1)))
        return rows, cols

    def right_columns(self, height, width):
        """Columns of the right view where the layer can appear: its left extent shifted by its
        disparities, which are sampled on a 9x9 grid over the extent (|dd/dx| <= 0.6 bounds what
        the samples miss between them)."""
        if self.kind in ("background", "ground"):
            return slice(0, width)
        x0, x1, y0, y1 = self.left_extent(height, width)
        xs = torch.linspace(x0, x1, 9)
        ys = torch.linspace(max(y0, 0.0), min(y1, float(height)), 9)
        d = self.disparity(xs[None, :].expand(9, 9), ys[:, None].expand(9, 9))
        margin = 0.6 * ((x1 - x0) + (y1 - y0)) / 8 + 2
        start = int(math.floor(x0 - float(d.max()) - margin))
        stop = int(math.ceil(x1 - float(d.min()) + margin))
        return slice(max(0, min(width, start)), max(0, min(width, stop)))

    def disparity(self, x, y):
        return self.disparity_and_slope(x, y)[0]

    def disparity_and_slope(self, x, y):
        """d(x, y) and dd/dx (zero where d is clamped to [0, max_disp - 1])."""
        return self._disparity_and_slope(x, self._row_terms(y))

    def _row_terms(self, y):
        """The y-only parts of d(x, y): gy * dy, and dy^2 (bowl), 0.5 * dy (ripple) or None (no curve).
        source_x computes them once for its Newton iterations, whose y stays fixed."""
        dy = y - self.cy
        curve_y = None if self.curve is None else dy.square() if self.curve[0] == "bowl" else 0.5 * dy
        return self.gy * dy, curve_y

    def _disparity_and_slope(self, x, row_terms):
        plane_y, curve_y = row_terms
        dx = x - self.cx
        d = self.d0 + self.gx * dx + plane_y
        if self.curve is None:
            slope = torch.full_like(x, self.gx)
        elif self.curve[0] == "bowl":
            d = d + self.curve[1] * (dx.square() + curve_y) / 2
            slope = self.gx + self.curve[1] * dx
        else:
            _, amplitude, period, phase = self.curve
            angle = 2 * math.pi * (dx + curve_y) / period + phase
            d = d + amplitude * torch.sin(angle)
            slope = self.gx + amplitude * 2 * math.pi / period * torch.cos(angle)
        inside = (d > 0.0) & (d < self.max_disp - 1.0)
        return d.clamp(0.0, self.max_disp - 1.0), torch.where(inside, slope, 0.0)

    def mask(self, x, y):
        if self.kind == "background":
            return torch.ones_like(x, dtype=torch.bool)
        if self.kind == "ground":
            return y >= self.horizon
        dx, dy = x - self.cx, y - self.cy
        u = dx * math.cos(self.angle) + dy * math.sin(self.angle)
        v = -dx * math.sin(self.angle) + dy * math.cos(self.angle)
        if self.kind == "ellipse":
            return (u / self.rx).square() + (v / self.ry).square() <= 1
        if self.kind in ("rectangle", "bar"):
            return (u.abs() <= self.rx) & (v.abs() <= self.ry)
        if self.kind == "lattice":
            bars = torch.remainder(u, self.period) < self.bar_width
            if self.crossed:
                bars |= torch.remainder(v, self.period) < self.bar_width
            return (u.abs() <= self.rx) & (v.abs() <= self.ry) & bars
        if self.kind == "polygon":
            un, vn = u / self.rx, v / self.ry
            inside = (un.abs() <= 1.2) & (vn.abs() <= 1.2)  # bounded even if the normals leave a gap
            for normal, offset in zip(self.normals.tolist(), self.offsets.tolist()):
                inside &= un * math.cos(normal) + vn * math.sin(normal) <= offset
            return inside
        # blob: thresholded smooth noise inside an elliptical window
        grid = torch.stack([(u / self.rx).clamp(-1, 1), (v / self.ry).clamp(-1, 1)], dim=-1).view(1, 1, -1, 2)
        field = F.grid_sample(self.blob, grid, mode="bicubic", align_corners=True).view(x.shape)
        return (field > 0.5) & ((u / self.rx).square() + (v / self.ry).square() <= 1)

    def colour(self, x, y, view="left"):
        """Colours [3, N] of the N surface points (x, y) (1-D tensors) as `view` sees them."""
        th, tw = self.texture.shape[1:]
        u = (x * self.tex_scale + self.tex_offset[0]) / (tw - 1) * 2 - 1
        v = (y * self.tex_scale + self.tex_offset[1]) / (th - 1) * 2 - 1
        grid = torch.stack([u, v], dim=-1).view(1, 1, -1, 2)
        colour = F.grid_sample(self.texture[None], grid, mode="bilinear", padding_mode="reflection",
                               align_corners=True)[0, :, 0]
        if not self.view_effects:
            return colour
        colour = colour * self.gains[1 if view == "right" else 0]
        if self.specular:
            hx, hy, radius, strength, shift = self.highlight
            hx = hx + shift if view == "right" else hx
            colour = colour + strength * torch.exp(-((x - hx).square() + (y - hy).square()) / (2 * radius**2))
        return colour.clamp(0, 1)

    def source_x(self, x_right, y, iterations=4):
        """Left-view x of the surface point that the right view sees at x_right, the root of
        f(x) = x - d(x, y) - x_right. f' = 1 - dd/dx >= 0.4, so Newton converges fast."""
        row_terms = self._row_terms(y)
        x = x_right + self._disparity_and_slope(x_right, row_terms)[0]
        for _ in range(iterations):
            d, slope = self._disparity_and_slope(x, row_terms)
            x = x - (x - d - x_right) / (1 - slope)
        return x


def _make_layers(g, config, paint=True):
    """The layers of a scene, drawn from g. With `paint` their textures are painted on the CPU; without, each
    layer's texture is its _TextureRecipe, for the batched renderer to paint on its device."""
    max_disp = config.max_disp
    layers = []

    def texture():
        pick = torch.rand((), generator=g).item()
        if pick < config.natural_texture_prob:
            name = NATURAL_TEXTURES[int(torch.randint(len(NATURAL_TEXTURES), (), generator=g))]
            recipe = _TextureRecipe("natural", name, tuple(_natural_texture(name).shape))
        else:
            pick -= config.natural_texture_prob
            kind = "flat" if pick < config.flat_texture_prob else \
                "repetitive" if pick - config.flat_texture_prob < config.repetitive_texture_prob else "noise"
            recipe = _TextureRecipe(kind, _DRAWS[kind](g, *_TEXTURE_SIZE), (3, *_TEXTURE_SIZE))
        return recipe.paint() if paint else recipe

    # the background stays above 0.5 px: disparity 0 (infinitely far) counts as unlabelled
    far = max(1.0, _uniform(g, 0, 0.5) * max_disp)
    layers.append(_Layer(g, config, "background", (0.5, far), texture()))
    if torch.rand((), generator=g).item() < config.ground_plane_prob:
        layers.append(_Layer(g, config, "ground", (far, far + 0.1 * max_disp), texture()))
    count = int(torch.randint(config.objects[0], config.objects[1] + 1, (), generator=g))
    for _ in range(count):
        if torch.rand((), generator=g).item() < config.thin_prob:
            kind = ("bar", "lattice")[int(torch.randint(2, (), generator=g))]
        else:
            kind = ("ellipse", "rectangle", "polygon", "blob")[int(torch.randint(4, (), generator=g))]
        # inverse-CDF draw of a density rising as t ** (near_bias - 1) over [far, 0.97 max_disp]
        near = far + (0.97 * max_disp - far) * torch.rand((), generator=g).item() ** (1 / config.near_bias)
        layers.append(_Layer(g, config, kind, (max(far, near - 0.1 * max_disp), near), texture()))
    return layers


def _front(layers, x, y, view):
    """z-buffer over one view: per pixel, the index of the nearest (largest-disparity) layer that
    covers it, that layer's disparity, and the left-view x of the surface point seen. Each layer
    is evaluated only inside its bounding box (shifted by its disparities in the right view)."""
    best_d = torch.full_like(y, -1.0)
    best_k = torch.zeros_like(y, dtype=torch.long)
    best_x = torch.zeros_like(y)
    H, W = y.shape
    for k, layer in enumerate(layers):
        rows, cols = layer.left_box(H, W)
        if view == "right":
            cols = layer.right_columns(H, W)
        xs, ys = x[rows, cols], y[rows, cols]
        if xs.numel() == 0:
            continue
        source = xs if view == "left" else layer.source_x(xs, ys)
        d = layer.disparity(source, ys)
        wins = layer.mask(source, ys) & (d > best_d[rows, cols])
        best_d[rows, cols] = torch.where(wins, d, best_d[rows, cols])
        best_k[rows, cols] = torch.where(wins, k, best_k[rows, cols])
        best_x[rows, cols] = torch.where(wins, source, best_x[rows, cols])
    return best_k, best_d, best_x


def _hidden(layers, front_k, front_d, x_other, y, view_of_other):
    """Pixels whose surface point is covered by a nearer layer in the other view: x_other is
    where they land there (right: x - d, left: x' + d). Each layer is checked only in its row
    band and for pixels landing inside its columns in the other view."""
    H, W = y.shape
    hidden = torch.zeros(H * W, dtype=torch.bool, device=front_k.device)
    # Row bands of the flattened images are contiguous, and 1-D index_select is much cheaper than 2-D indexing.
    x_other, y, front_k, front_d = x_other.reshape(-1), y.reshape(-1), front_k.reshape(-1), front_d.reshape(-1)
    for k, layer in enumerate(layers):
        rows, cols = layer.left_box(H, W)
        if view_of_other == "right":
            cols = layer.right_columns(H, W)
        band = slice(rows.start * W, rows.stop * W)
        band_x = x_other[band]
        near = (front_k[band] != k) & (band_x >= cols.start - 1) & (band_x < cols.stop + 1)
        idx = near.nonzero()[:, 0]
        if idx.numel() == 0:
            continue
        xs, ys = band_x.index_select(0, idx), y[band].index_select(0, idx)
        source = xs if view_of_other == "left" else layer.source_x(xs, ys)
        covered = layer.mask(source, ys) & (layer.disparity(source, ys) > front_d[band].index_select(0, idx) + 1e-3)
        hidden[band].index_fill_(0, idx[covered], True)
    return hidden.view(H, W)


def _shade(layers, winner, x, y, view):
    """Each pixel takes the colour of its winning layer; every layer shades only its own pixels."""
    image = torch.zeros(3, y.numel())
    winner, x, y = winner.flatten(), x.flatten(), y.flatten()
    for k, layer in enumerate(layers):
        where = (winner == k).nonzero()[:, 0]
        # index_select and index_copy_: far cheaper than advanced indexing here
        if where.numel():
            image.index_copy_(1, where, layer.colour(x.index_select(0, where), y.index_select(0, where), view))
    return image


def _draw_camera(g):
    """One view's camera: gain, gamma, the blur's sigma (None: no blur, 70 % of views), read and shot noise."""
    gain = _uniform(g, 0.8, 1.2)
    gamma = _uniform(g, 0.8, 1.25)
    blur = _uniform(g, 0.3, 1.2) if torch.rand((), generator=g).item() < 0.3 else None
    read, shot = _uniform(g, 0, 0.02), _uniform(g, 0, 0.03)
    return gain, gamma, blur, read, shot


def _blur_kernel(sigma):
    taps = torch.arange(-2, 3, dtype=torch.float32)
    kernel = torch.exp(-taps.square() / (2 * sigma**2))
    return kernel / kernel.sum()


def _photometric(g, image):
    gain, gamma, blur, read, shot = _draw_camera(g)
    image = (image.clamp(0, 1) * gain).clamp(0, 1) ** gamma
    if blur is not None:
        kernel = _blur_kernel(blur)
        image = F.conv2d(F.pad(image[:, None], (2, 2, 0, 0), mode="replicate"), kernel.view(1, 1, 1, 5))
        image = F.conv2d(F.pad(image, (0, 0, 2, 2), mode="replicate"), kernel.view(1, 1, 5, 1))[:, 0]
    # sensor noise: a read-noise floor and a shot-noise part that grows with the signal
    sigma = read + shot * image.clamp(min=0).sqrt()
    return (image + sigma * torch.randn(image.shape, generator=g)).clamp(0, 1)


def check_seed(seed):
    """A seed as an int: whole (a float is refused, not truncated onto another pair's) and in [0, 2^63), so that
    a pair's sensor noise, seeded with 2 * seed + 1, still seeds a generator."""
    try:
        value = operator.index(seed)
    except TypeError:
        value = None
    if value is None or isinstance(seed, bool):
        raise TypeError(f"seed must be an int, got {type(seed).__name__} {seed!r}")
    if not 0 <= value < 2**63:
        raise ValueError(f"seed must lie in [0, 2**63), got {value}")
    return value


def render_stereo_pair(seed, config=None):
    """Render the pair for ``seed`` (the same seed always gives the same pair).

    Returns a dict of float32 ``left``, ``right`` ``[3, H, W]`` in [0, 1], ``disparity`` ``[H, W]``
    (left view, exact), and bool ``[H, W]`` masks ``occluded`` (hidden in the right view),
    ``out_of_frame`` (x - d < 0) and ``valid`` (neither, and 0 < d < max_disp); and the right
    view's ``right_disparity`` and ``right_valid``, which a view-swapping flip needs.
    """
    config = config or SyntheticConfig()
    g = torch.Generator().manual_seed(check_seed(seed))
    layers = _make_layers(g, config)
    H, W = config.height, config.width
    y, x = torch.meshgrid(torch.arange(H, dtype=torch.float32), torch.arange(W, dtype=torch.float32), indexing="ij")

    left_k, disparity, left_x = _front(layers, x, y, "left")
    left = _shade(layers, left_k, left_x, y, "left").view(3, H, W)
    right_k, right_disparity, right_x = _front(layers, x, y, "right")
    right = _shade(layers, right_k, right_x, y, "right").view(3, H, W)

    # A left pixel is visible in the right view iff, at its match x - d, no other layer is nearer;
    # symmetrically for right pixels at x' + d in the left view.
    out_of_frame = x - disparity < 0
    occluded = _hidden(layers, left_k, disparity, x - disparity, y, "right") & ~out_of_frame
    valid = ~occluded & ~out_of_frame & (disparity > 0) & (disparity < config.max_disp)
    right_out = x + right_disparity > W - 1
    right_valid = ~_hidden(layers, right_k, right_disparity, x + right_disparity, y, "left") & ~right_out
    right_valid &= (right_disparity > 0) & (right_disparity < config.max_disp)

    if config.photometric:
        left, right = _photometric(g, left), _photometric(g, right)
    return {"left": left.contiguous(), "right": right.contiguous(), "disparity": disparity,
            "occluded": occluded, "out_of_frame": out_of_frame, "valid": valid,
            "right_disparity": right_disparity, "right_valid": right_valid}


# Batched rendering: render_stereo_pairs draws each scene on the CPU from its seed exactly as render_stereo_pair
# does (the layers, the textures' random numbers, the cameras), then renders every scene's k-th layer at once on
# the device, op for op the arithmetic of _Layer, over whole frames instead of each layer's box (the boxes still
# bound where a layer may win, as they do in render_stereo_pair). Only the sensor noise is drawn on the device.
_KIND_CODES = {"background": 0, "ground": 1, "ellipse": 2, "rectangle": 3, "bar": 3, "lattice": 4, "polygon": 5,
               "blob": 6}
_CURVE_CODES = {None: 0, "bowl": 1, "ripple": 2}
_MAX_SIDES = 7  # polygons have 3 to 7 sides
_FLOAT_FIELDS = ("cx", "cy", "rx", "ry", "cos", "sin", "d0", "gx", "gy", "horizon", "bowl", "amplitude", "period",
                 "phase", "ripple_slope", "lattice_period", "bar_width", "tex_scale", "tex_x", "tex_y", "gain_left",
                 "gain_right", "highlight_x", "highlight_x_right", "highlight_y", "highlight_spread",
                 "highlight_strength")
_SHADING_FIELDS = ("tex_scale", "tex_x", "tex_y", "gain_left", "gain_right", "highlight_x", "highlight_x_right",
                   "highlight_y", "highlight_spread", "highlight_strength")
_INT_FIELDS = ("exists", "kind", "curve", "crossed", "specular", "texture", "row0", "row1", "col0", "col1",
               "right_col0", "right_col1")


def _layer_fields(layer, height, width):
    """A layer's parameters as the numbers its methods compute with (Python floats, cast to float32 where they
    meet a tensor, as there)."""
    period = amplitude = phase = bowl = 0.0
    if layer.curve is not None and layer.curve[0] == "bowl":
        bowl = layer.curve[1]
    elif layer.curve is not None:
        _, amplitude, period, phase = layer.curve
    rows, cols = layer.left_box(height, width)
    right_cols = layer.right_columns(height, width)
    hx, hy, radius, strength, shift = layer.highlight
    return {"cx": layer.cx, "cy": layer.cy, "rx": layer.rx, "ry": layer.ry, "cos": math.cos(layer.angle),
            "sin": math.sin(layer.angle), "d0": layer.d0, "gx": layer.gx, "gy": layer.gy,
            "horizon": getattr(layer, "horizon", 0.0), "bowl": bowl, "amplitude": amplitude,
            "period": period or 1.0, "phase": phase,
            "ripple_slope": amplitude * 2 * math.pi / period if period else 0.0,
            "lattice_period": getattr(layer, "period", 1.0), "bar_width": getattr(layer, "bar_width", 0.0),
            "tex_scale": layer.tex_scale, "tex_x": layer.tex_offset[0], "tex_y": layer.tex_offset[1],
            "gain_left": layer.gains[0], "gain_right": layer.gains[1], "highlight_x": hx,
            "highlight_x_right": hx + shift, "highlight_y": hy, "highlight_spread": 2 * radius**2,
            "highlight_strength": strength, "exists": 1, "kind": _KIND_CODES[layer.kind],
            "curve": _CURVE_CODES[layer.curve[0] if layer.curve else None],
            "crossed": int(getattr(layer, "crossed", False)), "specular": int(layer.specular), "row0": rows.start,
            "row1": rows.stop, "col0": cols.start, "col1": cols.stop, "right_col0": right_cols.start,
            "right_col1": right_cols.stop}


class _Slot:
    """The k-th layer of every scene of a batch: each parameter a tensor [N, 1, 1] on the device."""

    def __init__(self, floats, ints, polygons, blobs, kinds, curves):
        self.__dict__.update({name: floats[:, i].view(-1, 1, 1) for i, name in enumerate(_FLOAT_FIELDS)})
        self.__dict__.update({name: ints[:, i].view(-1, 1, 1) for i, name in enumerate(_INT_FIELDS)})
        self.polygons, self.blobs = polygons, blobs  # [N, 3, sides], [N, 1, 6, 6]
        self.kinds, self.curves = kinds, curves  # the codes to compute (those present, or all)

    def row_terms(self, y):
        dy = y - self.cy
        return self.gy * dy, dy.square(), 0.5 * dy

    def disparity_and_slope(self, x, row_terms, max_disp):
        plane_y, bowl_y, ripple_y = row_terms
        dx = x - self.cx
        d = self.d0 + self.gx * dx + plane_y
        slope = self.gx.expand_as(x)
        if 1 in self.curves:
            d = torch.where(self.curve == 1, d + self.bowl * (dx.square() + bowl_y) / 2, d)
            slope = torch.where(self.curve == 1, self.gx + self.bowl * dx, slope)
        if 2 in self.curves:
            angle = 2 * math.pi * (dx + ripple_y) / self.period + self.phase
            d = torch.where(self.curve == 2, d + self.amplitude * torch.sin(angle), d)
            slope = torch.where(self.curve == 2, self.gx + self.ripple_slope * torch.cos(angle), slope)
        inside = (d > 0.0) & (d < max_disp - 1.0)
        return d.clamp(0.0, max_disp - 1.0), torch.where(inside, slope, 0.0)

    def source_x(self, x_right, y, max_disp, iterations=4):
        row_terms = self.row_terms(y)
        x = x_right + self.disparity_and_slope(x_right, row_terms, max_disp)[0]
        for _ in range(iterations):
            d, slope = self.disparity_and_slope(x, row_terms, max_disp)
            x = x - (x - d - x_right) / (1 - slope)
        return x

    def mask(self, x, y):
        dx, dy = x - self.cx, y - self.cy
        u = dx * self.cos + dy * self.sin
        v = -dx * self.sin + dy * self.cos
        mask = (self.kind == 0) | ((self.kind == 1) & (y >= self.horizon))
        if 2 in self.kinds:
            mask |= (self.kind == 2) & ((u / self.rx).square() + (v / self.ry).square() <= 1)
        if self.kinds & {3, 4}:
            box = (u.abs() <= self.rx) & (v.abs() <= self.ry)
            mask |= (self.kind == 3) & box
            if 4 in self.kinds:
                bars = torch.remainder(u, self.lattice_period) < self.bar_width
                bars |= (self.crossed == 1) & (torch.remainder(v, self.lattice_period) < self.bar_width)
                mask |= (self.kind == 4) & box & bars
        if 5 in self.kinds:
            un, vn = u / self.rx, v / self.ry
            inside = (self.kind == 5) & (un.abs() <= 1.2) & (vn.abs() <= 1.2)
            cos, sin, offsets = self.polygons.unbind(1)
            for side in range(_MAX_SIDES):  # missing sides have an infinite offset
                view = (-1, 1, 1)
                inside &= un * cos[:, side].view(view) + vn * sin[:, side].view(view) <= offsets[:, side].view(view)
            mask |= inside
        if 6 in self.kinds:
            grid = torch.stack([(u / self.rx).clamp(-1, 1), (v / self.ry).clamp(-1, 1)], dim=-1)
            field = F.grid_sample(self.blobs, grid, mode="bicubic", align_corners=True)[:, 0]
            mask |= (self.kind == 6) & (field > 0.5) & ((u / self.rx).square() + (v / self.ry).square() <= 1)
        return mask & (self.exists == 1)


def _natural_atlas(device):
    """Every natural texture packed in one [3, texels] tensor on `device`, with each one's (offset, height, width)."""
    key = ("atlas", str(device))
    if key not in _natural_cache:
        images = [_natural_texture(name) for name in NATURAL_TEXTURES]
        offsets = torch.tensor([0] + [image[0].numel() for image in images[:-1]]).cumsum(0).tolist()
        _natural_cache[key] = (upload(torch.cat([image.reshape(3, -1) for image in images], dim=1), device),
                               [(offset, image.shape[1], image.shape[2]) for offset, image in zip(offsets, images)])
    return _natural_cache[key]


class _Textures:
    """The textures of a batch packed in one [3, texels] tensor, sampled as grid_sample(mode="bilinear",
    padding_mode="reflection", align_corners=True) samples one: the natural ones once, the procedural ones painted
    together by kind. `ids[i]` is recipe i's texture."""

    def __init__(self, recipes, device):
        natural, places = _natural_atlas(device)
        blocks, self.ids = [natural], [None] * len(recipes)
        kinds = {}
        for i, recipe in enumerate(recipes):
            if recipe.kind == "natural":
                self.ids[i] = NATURAL_TEXTURES.index(recipe.draws)
            else:
                kinds.setdefault(recipe.kind, []).append(i)
        places, end = list(places), natural.shape[1]
        for kind, indices in kinds.items():
            _, height, width = recipes[indices[0]].shape
            if any(recipes[i].shape != recipes[indices[0]].shape for i in indices):
                raise ValueError(f"the {kind} textures of a batch must share one size to be painted together")
            painted = _PAINTERS[kind]([recipes[i].draws for i in indices], height, width, device)
            blocks.append(painted.transpose(0, 1).reshape(3, -1))
            for j, i in enumerate(indices):
                self.ids[i] = len(places)
                places.append((end + j * height * width, height, width))
            end += len(indices) * height * width
        self.storage = torch.cat(blocks, dim=1)
        self.offsets, self.heights, self.widths = (upload(torch.tensor(column), device) for column in zip(*places))

    @staticmethod
    def _reflect(coordinate, size):
        span = (size - 1).to(coordinate.dtype)
        folded = coordinate.abs()
        extra = torch.fmod(folded, span)
        flips = torch.floor(folded / span)
        reflected = torch.where(torch.remainder(flips, 2) == 0, extra, span - extra)
        return torch.where(size > 1, reflected, 0.0).clamp(min=0).minimum(span)

    def sample(self, texture, x, y):
        """Colours [N, 3, H, W] of texture ids [N, 1, 1] at texel coordinates x, y [N, H, W]."""
        height, width = self.heights[texture], self.widths[texture]
        # grid_sample's unnormalization of the normalized coordinates the layer computes
        u = ((x / (width - 1) * 2 - 1) + 1) / 2 * (width - 1)
        v = ((y / (height - 1) * 2 - 1) + 1) / 2 * (height - 1)
        u, v = self._reflect(u, width), self._reflect(v, height)
        u0, v0 = torch.floor(u), torch.floor(v)
        colour = 0
        for du, dv, weight in ((0, 0, (u0 + 1 - u) * (v0 + 1 - v)), (1, 0, (u - u0) * (v0 + 1 - v)),
                               (0, 1, (u0 + 1 - u) * (v - v0)), (1, 1, (u - u0) * (v - v0))):
            column, row = u0.long() + du, v0.long() + dv
            inside = (column < width) & (row < height)
            at = self.offsets[texture] + row.clamp(max=height - 1) * width + column.clamp(max=width - 1)
            values = self.storage[:, at.flatten()].view(3, *at.shape).transpose(0, 1)
            colour = colour + torch.where(inside[:, None], values, 0.0) * weight[:, None]
        return colour


def _as_numpy(draws):
    """Draws with their tensors as numpy arrays, which pickle as bytes (a tensor from a DataLoader worker takes
    a shared-memory segment of its own)."""
    if isinstance(draws, torch.Tensor):
        return draws.numpy()
    if isinstance(draws, (tuple, list)):
        return type(draws)(_as_numpy(d) for d in draws)
    return draws


class DrawnScene:
    """One seed's scene as render_scenes takes it, drawn on the CPU exactly as render_stereo_pair draws it: its
    layers' parameters (the numbers of _layer_fields, polygon sides, blob grids), their texture recipes and both
    views' cameras. Cheap to pickle: draw_scene runs in DataLoader workers while the GPU renders."""

    def __init__(self, seed, config):
        H, W = config.height, config.width
        seed = check_seed(seed)
        g = torch.Generator().manual_seed(seed)
        layers = _make_layers(g, config, paint=False)
        left = _draw_camera(g)
        # past the left view's sensor noise, which render_stereo_pair draws here: the same numbers for 32 k
        # of them (two per float64), without making them normal
        if (3 * H * W) % 32 == 0:
            torch.empty(3 * H * W // 2, dtype=torch.float64).uniform_(generator=g)
        else:
            torch.randn(3 * H * W, generator=g)
        self.seed, self.config, self.cameras = seed, config, (left, _draw_camera(g))
        self.fields = [_layer_fields(layer, H, W) for layer in layers]
        self.polygons = [[(math.cos(normal), math.sin(normal), offset)
                          for normal, offset in zip(layer.normals.tolist(), layer.offsets.tolist())]
                         if layer.kind == "polygon" else None for layer in layers]
        self.blobs = [layer.blob[0].numpy() if layer.kind == "blob" else None for layer in layers]
        self.recipes = [_TextureRecipe(layer.texture.kind, _as_numpy(layer.texture.draws), layer.texture.shape)
                        for layer in layers]


def draw_scene(seed, config=None):
    """The scene of render_stereo_pair(seed, config), drawn on the CPU, for render_scenes."""
    return DrawnScene(seed, config or SyntheticConfig())


def _front_slot(slot, k, x, y, best_d, best_k, best_x, right_view, max_disp):
    """One slot of _Scenes.front: where slot k covers a pixel nearer than the best so far, it wins."""
    rows = torch.arange(x.shape[1], device=x.device).view(1, -1, 1)
    cols = torch.arange(x.shape[2], device=x.device).view(1, 1, -1)
    col0, col1 = (slot.right_col0, slot.right_col1) if right_view else (slot.col0, slot.col1)
    in_box = (rows >= slot.row0) & (rows < slot.row1) & (cols >= col0) & (cols < col1)
    source = slot.source_x(x, y, max_disp) if right_view else x
    d = slot.disparity_and_slope(source, slot.row_terms(y), max_disp)[0]
    wins = in_box & slot.mask(source, y) & (d > best_d)
    return torch.where(wins, d, best_d), torch.where(wins, k, best_k), torch.where(wins, source, best_x)


def _hidden_slot(slot, k, front_k, front_d, x_other, y, hidden, other_is_right, max_disp):
    """One slot of _Scenes.hidden: pixels whose point, seen in the other view, lies behind slot k."""
    rows = torch.arange(x_other.shape[1], device=x_other.device).view(1, -1, 1)
    col0, col1 = (slot.right_col0, slot.right_col1) if other_is_right else (slot.col0, slot.col1)
    near = (rows >= slot.row0) & (rows < slot.row1) & (front_k != k) & (x_other >= col0 - 1) & \
        (x_other < col1 + 1)
    source = slot.source_x(x_other, y, max_disp) if other_is_right else x_other
    d = slot.disparity_and_slope(source, slot.row_terms(y), max_disp)[0]
    return hidden | (near & slot.mask(source, y) & (d > front_d + 1e-3))


# One function a view, so that a compiled one takes one graph for each batch size (the recompile limit counts per
# function).
def _front_left(slot, k, x, y, best_d, best_k, best_x, max_disp):
    return _front_slot(slot, k, x, y, best_d, best_k, best_x, False, max_disp)


def _front_right(slot, k, x, y, best_d, best_k, best_x, max_disp):
    return _front_slot(slot, k, x, y, best_d, best_k, best_x, True, max_disp)


def _hidden_left(slot, k, front_k, front_d, x_other, y, hidden, max_disp):
    return _hidden_slot(slot, k, front_k, front_d, x_other, y, hidden, False, max_disp)


def _hidden_right(slot, k, front_k, front_d, x_other, y, hidden, max_disp):
    return _hidden_slot(slot, k, front_k, front_d, x_other, y, hidden, True, max_disp)


_SLOT_STEPS = {("front", False): _front_left, ("front", True): _front_right, ("hidden", False): _hidden_left,
               ("hidden", True): _hidden_right}  # (pass, the right view?)
_ALL_KINDS, _ALL_CURVES = frozenset(_KIND_CODES.values()), frozenset(_CURVE_CODES.values())
_fused_steps = {}


def _slot_steps(fused):
    """The slots' passes, eager or compiled: fused, each slot's pass over the frames runs as a few kernels instead
    of a hundred full-frame ops. Fused slots compute every kind and curve, so one graph serves all slots and scenes
    of a batch size."""
    if fused and not _fused_steps:
        _fused_steps.update({key: torch.compile(step, dynamic=False) for key, step in _SLOT_STEPS.items()})
    return _fused_steps if fused else _SLOT_STEPS


class _Scenes:
    """A batch of drawn scenes as slots of tensors on `device`: slot k holds every scene's k-th layer. With `fused`
    the slots' passes run compiled (_slot_steps)."""

    def __init__(self, scenes, config, device, fused=False):
        n = len(scenes)
        self.config, self.device = config, device
        self.steps = _slot_steps(fused)
        self.cameras = [scene.cameras for scene in scenes]
        recipes = [recipe for scene in scenes for recipe in scene.recipes]
        self.textures = _Textures(recipes, device)
        first_texture = torch.tensor([0] + [len(scene.recipes) for scene in scenes[:-1]]).cumsum(0).tolist()
        self.slots, floats_of_slots, ints_of_slots = [], [], []
        blank = {**{name: 1.0 for name in _FLOAT_FIELDS}, **{name: 0 for name in _INT_FIELDS}}
        for k in range(max(len(scene.fields) for scene in scenes)):
            rows = [dict(scene.fields[k], texture=self.textures.ids[first + k]) if k < len(scene.fields) else blank
                    for scene, first in zip(scenes, first_texture)]
            floats = torch.tensor([[row[name] for name in _FLOAT_FIELDS] for row in rows], dtype=torch.float32)
            ints = torch.tensor([[row[name] for name in _INT_FIELDS] for row in rows])
            polygons = torch.zeros(n, 3, _MAX_SIDES)
            polygons[:, 2] = math.inf
            blobs = torch.zeros(n, 1, 6, 6)
            for i, scene in enumerate(scenes):
                if k < len(scene.fields) and scene.polygons[k] is not None:
                    sides = torch.tensor(scene.polygons[k])
                    polygons[i, :, : len(sides)] = sides.T
                if k < len(scene.fields) and scene.blobs[k] is not None:
                    blobs[i] = torch.from_numpy(scene.blobs[k])
            floats_of_slots.append(floats)
            ints_of_slots.append(ints)
            slot = _Slot(upload(floats, device), upload(ints, device), upload(polygons, device), upload(blobs, device),
                         _ALL_KINDS if fused else frozenset(row["kind"] for row in rows if row["exists"]),
                         _ALL_CURVES if fused else frozenset(row["curve"] for row in rows if row["exists"]))
            self.slots.append(slot)
        # the slots' numbers as tensors, which a compiled step takes without a graph for each
        self.slot_numbers = upload(torch.arange(len(self.slots)), device).unbind()
        # [K, N, fields] of what shading reads, to gather each pixel's from its winning slot
        shading = [_FLOAT_FIELDS.index(name) for name in _SHADING_FIELDS]
        self.shading_floats = upload(torch.stack(floats_of_slots)[:, :, shading], device)
        self.shading_ints = upload(torch.stack(ints_of_slots)[:, :, [_INT_FIELDS.index("texture"),
                                                                     _INT_FIELDS.index("specular")]], device)

    def front(self, x, y, view):
        """_front over every scene: the winning slot, its disparity and the left-view x seen."""
        best_d = torch.full_like(x, -1.0)
        best_k = torch.zeros_like(x, dtype=torch.long)
        best_x = torch.zeros_like(x)
        step = self.steps["front", view == "right"]
        for k, slot in enumerate(self.slots):
            best_d, best_k, best_x = step(slot, self.slot_numbers[k], x, y, best_d, best_k, best_x,
                                          self.config.max_disp)
        return best_k, best_d, best_x

    def hidden(self, front_k, front_d, x_other, y, view_of_other):
        """_hidden over every scene."""
        hidden = torch.zeros_like(front_k, dtype=torch.bool)
        step = self.steps["hidden", view_of_other == "right"]
        for k, slot in enumerate(self.slots):
            hidden = step(slot, self.slot_numbers[k], front_k, front_d, x_other, y, hidden, self.config.max_disp)
        return hidden

    def shade(self, winner, x, y, view):
        """_shade over every scene: [N, 3, H, W], each pixel in the colour of its winning slot's surface."""
        scene = torch.arange(x.shape[0], device=self.device).view(-1, 1, 1)
        floats = self.shading_floats[winner, scene].unbind(-1)
        texture, specular = self.shading_ints[winner, scene].unbind(-1)
        scale, tex_x, tex_y, gain_left, gain_right, hx_left, hx_right, hy, spread, strength = floats
        colour = self.textures.sample(texture, x * scale + tex_x, y * scale + tex_y)
        if not self.config.photometric:
            return colour
        colour = colour * (gain_right if view == "right" else gain_left)[:, None]
        hx = hx_right if view == "right" else hx_left
        glint = strength * torch.exp(-((x - hx).square() + (y - hy).square()) / spread)
        return torch.where((specular == 1)[:, None], colour + glint[:, None], colour).clamp(0, 1)

    def photometric(self, images, view, seeds):
        """_photometric over every scene, the sensor noise drawn on the device from each pair's seed."""
        cameras = [cameras[0 if view == "left" else 1] for cameras in self.cameras]
        gain, gamma, read, shot = (_per_texture([c[i] for c in cameras], self.device) for i in (0, 1, 3, 4))
        images = (images.clamp(0, 1) * gain).clamp(0, 1) ** gamma
        identity = torch.tensor([0.0, 0.0, 1.0, 0.0, 0.0])
        kernels = upload(torch.stack([identity if c[2] is None else _blur_kernel(c[2]) for c in cameras]), self.device)
        n, _, H, W = images.shape
        weight = kernels.repeat_interleave(3, dim=0)
        blurred = F.conv2d(F.pad(images.reshape(1, 3 * n, H, W), (2, 2, 0, 0), mode="replicate"),
                           weight.view(3 * n, 1, 1, 5), groups=3 * n)
        blurred = F.conv2d(F.pad(blurred, (0, 0, 2, 2), mode="replicate"), weight.view(3 * n, 1, 5, 1), groups=3 * n)
        images = blurred.view(n, 3, H, W)
        sigma = read + shot * images.clamp(min=0).sqrt()
        offset = 0 if view == "left" else 1
        noise = torch.stack([torch.randn(3, H, W, device=self.device,
                                         generator=torch.Generator(self.device).manual_seed(2 * seed + offset))
                             for seed in seeds])
        return (images + sigma * noise).clamp(0, 1)


def render_stereo_pairs(seeds, config=None, device="cpu"):
    """Render the pairs of `seeds` at once on `device`: the dict of render_stereo_pair, each entry with a leading
    batch dimension. The scenes (layers, textures and cameras) are those of render_stereo_pair(seed): the
    disparities and masks agree with it to float rounding on any device, and the images up to the sensor noise,
    which is drawn on the device (and the rounding of its functions)."""
    config = config or SyntheticConfig()
    seeds = list(seeds)
    if not seeds:
        raise ValueError("seeds must name at least one pair")
    return render_scenes([DrawnScene(seed, config) for seed in seeds], config, device)


def render_scenes(scenes, config=None, device="cpu", fused=False):
    """render_stereo_pairs of scenes already drawn (draw_scene, with the same config). `fused` compiles the
    layers' passes (torch.compile, once for each frame and batch size): the same pairs to float rounding, for far
    less memory traffic, which is what bounds the renderer on a GPU."""
    config = config or SyntheticConfig()
    if not scenes:
        raise ValueError("scenes must hold at least one scene")
    for scene in scenes:
        if scene.config != config:
            raise ValueError(f"scene {scene.seed} was drawn with {scene.config}, not with the config {config}")
    device = torch.device(device)
    seeds = [scene.seed for scene in scenes]
    scenes = _Scenes(scenes, config, device, fused)
    n, H, W = len(seeds), config.height, config.width
    y, x = torch.meshgrid(torch.arange(H, dtype=torch.float32, device=device),
                          torch.arange(W, dtype=torch.float32, device=device), indexing="ij")
    x, y = x.expand(n, H, W), y.expand(n, H, W)
    left_k, disparity, left_x = scenes.front(x, y, "left")
    left = scenes.shade(left_k, left_x, y, "left")
    right_k, right_disparity, right_x = scenes.front(x, y, "right")
    right = scenes.shade(right_k, right_x, y, "right")
    out_of_frame = x - disparity < 0
    occluded = scenes.hidden(left_k, disparity, x - disparity, y, "right") & ~out_of_frame
    valid = ~occluded & ~out_of_frame & (disparity > 0) & (disparity < config.max_disp)
    right_out = x + right_disparity > W - 1
    right_valid = ~scenes.hidden(right_k, right_disparity, x + right_disparity, y, "left") & ~right_out
    right_valid &= (right_disparity > 0) & (right_disparity < config.max_disp)
    if config.photometric:
        left, right = scenes.photometric(left, "left", seeds), scenes.photometric(right, "right", seeds)
    return {"left": left.contiguous(), "right": right.contiguous(), "disparity": disparity,
            "occluded": occluded, "out_of_frame": out_of_frame, "valid": valid,
            "right_disparity": right_disparity, "right_valid": right_valid}
