// Native CPU rasterisation of 3D Gaussians: projection and tile compositing, forward and backward.
//
// The C++ half of physmani_ms.world_model.native_rasterizer (see its docstring). project() does
// the EWA projection of rasterizer.py's splat(); forward() bins the projected Gaussians into 16x16
// tiles, composites each tile front to back, and backward() runs back to front from the saved
// final transmittance, as gsplat's rasterize_to_pixels does on the GPU; project_backward() carries
// the 2D gradients on to the means, quaternions and scales.
//
// Shapes (C cameras, N Gaussians, D = 3 colour channels, 4 with expected depth):
//   means [N, 3] m, quats [N, 4] wxyz, scales [N, 3] m, viewmats [C, 4, 4] OpenCV world-to-camera,
//   Ks [C, 3, 3]; means2d [C, N, 2] px, conics [C, N, 3] (A, B, C of the inverse 2D covariance),
//   depths [C, N] camera z (m), opacities [N], colors [N, 3],
//   boxes [C, N, 4] int32 pixel box (x0, x1, y0, y1), half-open, empty where not visible,
//   order [C, N] int64 Gaussians of each camera sorted by depth (ties by index).
// Pixel (px, py) has its centre at (px + 0.5, py + 0.5); a pair (pixel, Gaussian) is evaluated
// only where the pixel lies inside the Gaussian's box.
//
// Work items are blocks of Gaussians (projection) and (camera, tile) (compositing); threads take
// them one at a time (parallel_items). Each item writes only its own outputs, and the compositing
// backward its own slice of per-entry gradients, which are summed per Gaussian afterwards in a
// fixed order: results do not depend on the number of threads.

#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <algorithm>
#include <cmath>
#include <vector>

namespace {

constexpr int TILE = 16;
constexpr int TILE_PIXELS = TILE * TILE;
constexpr int ENTRY_GRADS = 10;  // mean2d x/y, conic A/B/C, opacity, r/g/b, depth

struct Constants {
  double alpha_min, alpha_max, t_min;
};

// Runs fn(item) for every item in [0, n) on at::get_num_threads() threads (torch.set_num_threads),
// each taking the next item as it finishes one. The threads are OpenMP's, the same pool as torch's
// own ops (the extension links libgomp by soname, which resolves to the one torch has loaded): a
// pool of its own would wait for cores that torch's idle OpenMP threads spin on after each op.
template <typename F>
void parallel_items(int64_t n, const F& fn) {
  const int workers = static_cast<int>(std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), n)));
#pragma omp parallel for schedule(dynamic, 1) num_threads(workers)
  for (int64_t item = 0; item < n; ++item) fn(item);
}

struct Bins {
  at::Tensor offsets;  // [C * tiles + 1] int64: entries of (camera, tile) k are offsets[k]..offsets[k+1]
  at::Tensor entries;  // [E] int32 Gaussian index, depth-sorted within each (camera, tile)
};

Bins bin_tiles(const at::Tensor& boxes, const at::Tensor& order, int64_t tiles_x, int64_t tiles_y) {
  const int64_t C = boxes.size(0), N = boxes.size(1), tiles = tiles_x * tiles_y;
  const int32_t* box = boxes.data_ptr<int32_t>();
  const int64_t* ord = order.data_ptr<int64_t>();
  std::vector<int64_t> counts(C * tiles + 1, 0);
  auto tile_range = [&](int64_t c, int64_t g, int64_t& tx0, int64_t& tx1, int64_t& ty0, int64_t& ty1) {
    const int32_t* b = box + (c * N + g) * 4;
    if (b[1] <= b[0] || b[3] <= b[2]) return false;
    tx0 = b[0] / TILE, tx1 = (b[1] - 1) / TILE + 1, ty0 = b[2] / TILE, ty1 = (b[3] - 1) / TILE + 1;
    return true;
  };
  parallel_items(C, [&](int64_t c) {
    for (int64_t g = 0; g < N; ++g) {
        int64_t tx0, tx1, ty0, ty1;
        if (!tile_range(c, g, tx0, tx1, ty0, ty1)) continue;
      for (int64_t ty = ty0; ty < ty1; ++ty)
        for (int64_t tx = tx0; tx < tx1; ++tx) ++counts[c * tiles + ty * tiles_x + tx + 1];
    }
  });
  for (size_t k = 1; k < counts.size(); ++k) counts[k] += counts[k - 1];
  Bins bins{at::from_blob(counts.data(), {C * tiles + 1}, at::kLong).clone(),
            at::empty({counts.back()}, at::kInt)};
  int32_t* entries = bins.entries.data_ptr<int32_t>();
  parallel_items(C, [&](int64_t c) {
    std::vector<int64_t> fill(counts.begin() + c * tiles, counts.begin() + (c + 1) * tiles);
    for (int64_t i = 0; i < N; ++i) {
      const int64_t g = ord[c * N + i];
      int64_t tx0, tx1, ty0, ty1;
      if (!tile_range(c, g, tx0, tx1, ty0, ty1)) continue;
      for (int64_t ty = ty0; ty < ty1; ++ty)
        for (int64_t tx = tx0; tx < tx1; ++tx) entries[fill[ty * tiles_x + tx]++] = static_cast<int32_t>(g);
    }
  });
  return bins;
}

// One Gaussian of one camera, read once per tile entry.
template <typename scalar_t>
struct Splat {
  scalar_t mx, my, A, B, Cc, opacity, z;
  const scalar_t* color;
  int32_t x0, x1, y0, y1;
};

template <typename scalar_t>
Splat<scalar_t> load_splat(const scalar_t* means2d, const scalar_t* conics, const scalar_t* depths,
                           const scalar_t* opacities, const scalar_t* colors, const int32_t* boxes,
                           int64_t c, int64_t N, int64_t g) {
  const int64_t cg = c * N + g;
  return {means2d[cg * 2], means2d[cg * 2 + 1], conics[cg * 3], conics[cg * 3 + 1], conics[cg * 3 + 2],
          opacities[g], depths[cg], colors + g * 3,
          boxes[cg * 4], boxes[cg * 4 + 1], boxes[cg * 4 + 2], boxes[cg * 4 + 3]};
}

// Per row py, the pixels within [x0, x1) where a splat can reach alpha >= alpha_min: the row's
// chord of the ellipse sigma <= log(opacity / alpha_min), widened by a relative margin and a
// pixel on each side, so that it only skips pairs that the exact test would drop. Set up once
// per splat; span() is false where the row (or the whole splat, opacity < alpha_min) has none.
// floor(v) for |v| < 2^30 without a libm call (the baseline x86-64 target has no roundsd).
inline int64_t floor_to_int(double v) {
  v = std::min(std::max(v, -1073741824.0), 1073741824.0);
  const int64_t t = static_cast<int64_t>(v);
  return t - (static_cast<double>(t) > v);
}

struct RowSpans {
  // With dy = py + 0.5 - my: chord centre mx - 0.5 - b_a dy, half-width sqrt(k1 dy^2 + k2).
  double mx, my, b_a, k1, k2, reach;
  bool none, ellipse;

  template <typename scalar_t>
  RowSpans(const Splat<scalar_t>& s, double alpha_min)
      : mx(s.mx), my(s.my), b_a(0), k1(0), k2(0), reach(INFINITY), none(s.opacity < alpha_min),
        ellipse(s.A > 0) {
    if (none) return;  // alpha <= opacity everywhere
    const double A = s.A, B = s.B, Cc = s.Cc, cut = std::log(static_cast<double>(s.opacity) / alpha_min);
    reach = cut + 1e-4 * (1.0 + cut);  // sigma above it: alpha < alpha_min for sure
    if (!ellipse) return;
    // 0.5 A dx^2 + B dy dx + 0.5 C dy^2 <= reach, solved for dx.
    b_a = B / A, k1 = (B * B - A * Cc) / (A * A), k2 = 2.0 * reach / A;
  }

  // The rows within [y0, y1) that the ellipse reaches (all of them where it is not one).
  void rows(int64_t y0, int64_t y1, int64_t& lo, int64_t& hi) const {
    if (none) {
      lo = hi = y0;
      return;
    }
    lo = y0, hi = y1;
    if (!ellipse || !(k1 < 0)) return;
    const double reach_y = std::sqrt(-k2 / k1);  // k1 dy^2 + k2 >= 0
    lo = std::max<int64_t>(y0, floor_to_int(my - 0.5 - reach_y));
    hi = std::min<int64_t>(y1, floor_to_int(my - 0.5 + reach_y) + 2);
  }

  bool span(int64_t py, int64_t x0, int64_t x1, int64_t& lo, int64_t& hi) const {
    if (!ellipse) {  // not an ellipse: leave every pixel to the exact test
      lo = x0, hi = x1;
      return true;
    }
    const double dy = py + 0.5 - my, half2 = k1 * dy * dy + k2;
    if (half2 < 0) return false;
    const double half = std::sqrt(half2), centre = mx - 0.5 - b_a * dy;
    lo = std::max<int64_t>(x0, floor_to_int(centre - half));
    hi = std::min<int64_t>(x1, floor_to_int(centre + half) + 2);
    return lo < hi;
  }
};

// sigma = 0.5 (A dx^2 + C dy^2) + B dx dy, with (dx, dy) = pixel centre - mean, in the torch
// path's order of operations; the row's terms are set up once per row.
template <typename scalar_t>
struct RowSigma {
  scalar_t dy, c_term;

  RowSigma(const Splat<scalar_t>& s, int64_t py)
      : dy(static_cast<scalar_t>(py) + static_cast<scalar_t>(0.5) - s.my), c_term(s.Cc * (dy * dy)) {}

  scalar_t operator()(const Splat<scalar_t>& s, int64_t px, scalar_t& dx) const {
    dx = static_cast<scalar_t>(px) + static_cast<scalar_t>(0.5) - s.mx;
    return static_cast<scalar_t>(0.5) * (s.A * (dx * dx) + c_term) + s.B * dx * dy;
  }
};

// Calls visit(i, dx, dy, vis, raw, alpha) for each pixel i (row-major index in the tile at ox, oy
// of tw x th pixels) that lies in the box of splat s and is not skip(i), where sigma >= 0 and
// alpha = min(alpha_max, raw) >= alpha_min, with raw = opacity * vis and vis = exp(-sigma):
// the pairs that forward and backward composite, in the same order.
template <typename scalar_t, typename Skip, typename Visit>
inline void for_each_pair(const Splat<scalar_t>& s, int64_t ox, int64_t oy, int64_t tw, int64_t th,
                          const Constants& k, const Skip& skip, const Visit& visit) {
  const int64_t x0 = std::max<int64_t>(s.x0, ox), x1 = std::min<int64_t>(s.x1, ox + tw);
  const int64_t y0 = std::max<int64_t>(s.y0, oy), y1 = std::min<int64_t>(s.y1, oy + th);
  const RowSpans spans(s, k.alpha_min);
  int64_t lo, hi, r0, r1;
  spans.rows(y0, y1, r0, r1);
  for (int64_t py = r0; py < r1; ++py) {
    if (!spans.span(py, x0, x1, lo, hi)) continue;
    const RowSigma<scalar_t> row(s, py);
    for (int64_t px = lo; px < hi; ++px) {
      const int64_t i = (py - oy) * TILE + (px - ox);
      if (skip(i)) continue;
      scalar_t dx;
      const scalar_t sigma = row(s, px, dx);
      if (sigma < 0 || sigma > spans.reach) continue;
      const scalar_t vis = std::exp(-sigma), raw = s.opacity * vis;
      const scalar_t alpha = std::min(static_cast<scalar_t>(k.alpha_max), raw);
      if (alpha < static_cast<scalar_t>(k.alpha_min)) continue;
      visit(i, dx, row.dy, vis, raw, alpha);
    }
  }
}

template <typename scalar_t>
void forward_impl(const at::Tensor& means2d_t, const at::Tensor& conics_t, const at::Tensor& depths_t,
                  const at::Tensor& opacities_t, const at::Tensor& colors_t, const at::Tensor& boxes_t,
                  const Bins& bins, int64_t width, int64_t height, bool with_depth, const Constants& k,
                  at::Tensor& out_t, at::Tensor& alpha_t, at::Tensor& t_final_t, at::Tensor& last_t) {
  const int64_t C = means2d_t.size(0), N = means2d_t.size(1), D = with_depth ? 4 : 3;
  const int64_t tiles_x = (width + TILE - 1) / TILE, tiles_y = (height + TILE - 1) / TILE;
  const scalar_t *means2d = means2d_t.data_ptr<scalar_t>(), *conics = conics_t.data_ptr<scalar_t>(),
                 *depths = depths_t.data_ptr<scalar_t>(), *opacities = opacities_t.data_ptr<scalar_t>(),
                 *colors = colors_t.data_ptr<scalar_t>();
  const int32_t* boxes = boxes_t.data_ptr<int32_t>();
  const int64_t* offsets = bins.offsets.data_ptr<int64_t>();
  const int32_t* entries = bins.entries.data_ptr<int32_t>();
  scalar_t *out = out_t.data_ptr<scalar_t>(), *alpha_out = alpha_t.data_ptr<scalar_t>();
  double* t_final = t_final_t.data_ptr<double>();
  int32_t* last_out = last_t.data_ptr<int32_t>();

  parallel_items(C * tiles_x * tiles_y, [&](int64_t item) {
    const int64_t c = item / (tiles_x * tiles_y), tile = item % (tiles_x * tiles_y);
    const int64_t ox = (tile % tiles_x) * TILE, oy = (tile / tiles_x) * TILE;
    const int64_t tw = std::min<int64_t>(TILE, width - ox), th = std::min<int64_t>(TILE, height - oy);
    double T[TILE_PIXELS], acc[TILE_PIXELS][5] = {};
    int32_t last[TILE_PIXELS];
    bool done[TILE_PIXELS] = {};
    std::fill(T, T + TILE_PIXELS, 1.0);
    std::fill(last, last + TILE_PIXELS, -1);
    int64_t remaining = tw * th;
    const int64_t begin = offsets[item], end = offsets[item + 1];
    for (int64_t e = begin; e < end && remaining > 0; ++e) {
      const Splat<scalar_t> s = load_splat(means2d, conics, depths, opacities, colors, boxes, c, N, entries[e]);
      const double channel[5] = {static_cast<double>(s.color[0]), static_cast<double>(s.color[1]),
                                 static_cast<double>(s.color[2]), 1.0, static_cast<double>(s.z)};
      const auto skip = [&](int64_t i) { return done[i]; };
      for_each_pair(s, ox, oy, tw, th, k, skip, [&](int64_t i, scalar_t, scalar_t, scalar_t, scalar_t, scalar_t alpha) {
        const double next_T = T[i] * (1.0 - static_cast<double>(alpha));
        if (next_T <= k.t_min) {  // exclusive, as gsplat: this pair and all behind it are dropped
          done[i] = true;
          --remaining;
          return;
        }
        const double w = static_cast<double>(alpha) * T[i];
        acc[i][0] += w * channel[0];
        acc[i][1] += w * channel[1];
        acc[i][2] += w * channel[2];
        acc[i][3] += w;
        acc[i][4] += w * channel[4];
        T[i] = next_T;
        last[i] = static_cast<int32_t>(e - begin);
      });
    }
    for (int64_t py = oy; py < oy + th; ++py)
      for (int64_t px = ox; px < ox + tw; ++px) {
        const int64_t i = (py - oy) * TILE + (px - ox), p = (c * height + py) * width + px;
        for (int ch = 0; ch < 3; ++ch) out[p * D + ch] = static_cast<scalar_t>(acc[i][ch]);
        if (with_depth) out[p * D + 3] = static_cast<scalar_t>(acc[i][4] / std::max(acc[i][3], 1e-10));
        alpha_out[p] = static_cast<scalar_t>(acc[i][3]);
        t_final[p] = T[i];
        last_out[p] = last[i];
      }
  });
}

template <typename scalar_t>
void backward_impl(const at::Tensor& means2d_t, const at::Tensor& conics_t, const at::Tensor& depths_t,
                   const at::Tensor& opacities_t, const at::Tensor& colors_t, const at::Tensor& boxes_t,
                   const at::Tensor& offsets_t, const at::Tensor& entries_t, const at::Tensor& out_t,
                   const at::Tensor& alpha_t, const at::Tensor& t_final_t, const at::Tensor& last_t,
                   const at::Tensor& v_out_t, const at::Tensor& v_alpha_t, int64_t width, int64_t height,
                   const Constants& k, at::Tensor& entry_grads_t) {
  const int64_t C = means2d_t.size(0), N = means2d_t.size(1), D = out_t.size(3);
  const bool with_depth = D == 4;
  const int64_t tiles_x = (width + TILE - 1) / TILE, tiles_y = (height + TILE - 1) / TILE;
  const scalar_t *means2d = means2d_t.data_ptr<scalar_t>(), *conics = conics_t.data_ptr<scalar_t>(),
                 *depths = depths_t.data_ptr<scalar_t>(), *opacities = opacities_t.data_ptr<scalar_t>(),
                 *colors = colors_t.data_ptr<scalar_t>(), *out = out_t.data_ptr<scalar_t>(),
                 *alpha_out = alpha_t.data_ptr<scalar_t>(), *v_out = v_out_t.data_ptr<scalar_t>(),
                 *v_alpha_out = v_alpha_t.data_ptr<scalar_t>();
  const int32_t* boxes = boxes_t.data_ptr<int32_t>();
  const int64_t* offsets = offsets_t.data_ptr<int64_t>();
  const int32_t* entries = entries_t.data_ptr<int32_t>();
  const double* t_final = t_final_t.data_ptr<double>();
  const int32_t* last_in = last_t.data_ptr<int32_t>();
  double* entry_grads = entry_grads_t.data_ptr<double>();

  parallel_items(C * tiles_x * tiles_y, [&](int64_t item) {
    const int64_t c = item / (tiles_x * tiles_y), tile = item % (tiles_x * tiles_y);
    const int64_t ox = (tile % tiles_x) * TILE, oy = (tile / tiles_x) * TILE;
    const int64_t tw = std::min<int64_t>(TILE, width - ox), th = std::min<int64_t>(TILE, height - oy);
    // Per pixel: transmittance behind the current pair, the gradient of each accumulated channel
    // (r, g, b, alpha, depth sum), and each channel's sum over the pairs behind.
    double T[TILE_PIXELS], v[TILE_PIXELS][5], behind[TILE_PIXELS][5] = {};
    int32_t last[TILE_PIXELS];
    std::fill(last, last + TILE_PIXELS, -1);
    for (int64_t py = oy; py < oy + th; ++py)
      for (int64_t px = ox; px < ox + tw; ++px) {
        const int64_t i = (py - oy) * TILE + (px - ox), p = (c * height + py) * width + px;
        T[i] = t_final[p];
        last[i] = last_in[p];
        for (int ch = 0; ch < 3; ++ch) v[i][ch] = v_out[p * D + ch];
        v[i][3] = v_alpha_out[p];
        v[i][4] = 0.0;
        const double acc = alpha_out[p];
        if (with_depth && acc > 0) {  // expected depth = depth sum / max(alpha, 1e-10)
          const double a = std::max(acc, 1e-10), v_ed = v_out[p * D + 3];
          v[i][4] = v_ed / a;
          if (acc >= 1e-10) v[i][3] -= v_ed * static_cast<double>(out[p * D + 3]) / a;
        }
      }
    const int64_t begin = offsets[item], end = offsets[item + 1];
    for (int64_t e = end - 1; e >= begin; --e) {
      const int32_t position = static_cast<int32_t>(e - begin);
      const Splat<scalar_t> s = load_splat(means2d, conics, depths, opacities, colors, boxes, c, N, entries[e]);
      const double channel[5] = {static_cast<double>(s.color[0]), static_cast<double>(s.color[1]),
                                 static_cast<double>(s.color[2]), 1.0, static_cast<double>(s.z)};
      double g[ENTRY_GRADS] = {};
      const auto skip = [&](int64_t i) { return position > last[i]; };
      for_each_pair(s, ox, oy, tw, th, k, skip, [&](int64_t i, scalar_t dx, scalar_t dy, scalar_t vis, scalar_t raw,
                                                    scalar_t alpha) {
        const double a = alpha, ra = 1.0 / (1.0 - a);
        T[i] *= ra;  // transmittance in front of this pair
        const double w = a * T[i];
        double v_a = 0.0;
        for (int ch = 0; ch < 5; ++ch) {
          v_a += v[i][ch] * (channel[ch] * T[i] - behind[i][ch] * ra);
          behind[i][ch] += channel[ch] * w;
        }
        g[6] += w * v[i][0];
        g[7] += w * v[i][1];
        g[8] += w * v[i][2];
        g[9] += w * v[i][4];
        if (raw <= static_cast<scalar_t>(k.alpha_max)) {  // the clamp passes no gradient
          const double v_sigma = -static_cast<double>(raw) * v_a, ddx = dx, ddy = dy;
          g[5] += static_cast<double>(vis) * v_a;
          g[2] += 0.5 * ddx * ddx * v_sigma;
          g[3] += ddx * ddy * v_sigma;
          g[4] += 0.5 * ddy * ddy * v_sigma;
          g[0] -= (s.A * ddx + s.B * ddy) * v_sigma;
          g[1] -= (s.B * ddx + s.Cc * ddy) * v_sigma;
        }
      });
      std::copy(g, g + ENTRY_GRADS, entry_grads + e * ENTRY_GRADS);
    }
  });
}


// ---- projection ------------------------------------------------------------------------------
// EWA projection of one Gaussian into one camera, as rasterizer.py's project() and splat():
// camera point p = R_cam m + t; 2D mean (fx x / z + cx, fy y / z + cy) with z clamped to 1e-6;
// M = J R_cam R(q) diag(s) with J taken at (x, y) clamped to 1.3x the field of view; 2D
// covariance M M^T + eps2d I; conic its inverse. Quaternions wxyz, normalised here.

template <typename scalar_t>
struct Camera {
  scalar_t R[3][3], t[3], fx, fy, cx, cy, lim_x_neg, lim_x_pos, lim_y_neg, lim_y_pos;
};

template <typename scalar_t>
Camera<scalar_t> load_camera(const scalar_t* viewmats, const scalar_t* Ks, int64_t c, int64_t width, int64_t height) {
  Camera<scalar_t> cam;
  const scalar_t* V = viewmats + c * 16;
  const scalar_t* K = Ks + c * 9;
  for (int i = 0; i < 3; ++i) {
    for (int j = 0; j < 3; ++j) cam.R[i][j] = V[i * 4 + j];
    cam.t[i] = V[i * 4 + 3];
  }
  cam.fx = K[0], cam.fy = K[4], cam.cx = K[2], cam.cy = K[5];
  const scalar_t tan_x = static_cast<scalar_t>(0.5 * width) / cam.fx, tan_y = static_cast<scalar_t>(0.5 * height) / cam.fy;
  cam.lim_x_pos = (static_cast<scalar_t>(width) - cam.cx) / cam.fx + static_cast<scalar_t>(0.3) * tan_x;
  cam.lim_x_neg = cam.cx / cam.fx + static_cast<scalar_t>(0.3) * tan_x;
  cam.lim_y_pos = (static_cast<scalar_t>(height) - cam.cy) / cam.fy + static_cast<scalar_t>(0.3) * tan_y;
  cam.lim_y_neg = cam.cy / cam.fy + static_cast<scalar_t>(0.3) * tan_y;
  return cam;
}

// Rotation of the normalised wxyz quaternion q / |q|, with its columns scaled by s.
template <typename scalar_t>
void rotation_scaled(const scalar_t* q, const scalar_t* s, scalar_t qn[4], scalar_t& norm, scalar_t R[3][3],
                     scalar_t RS[3][3]) {
  norm = std::sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
  const scalar_t inv = scalar_t(1) / std::max(norm, static_cast<scalar_t>(1e-12));
  for (int k = 0; k < 4; ++k) qn[k] = q[k] * inv;
  const scalar_t w = qn[0], x = qn[1], y = qn[2], z = qn[3];
  const scalar_t M[3][3] = {{1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)},
                            {2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)},
                            {2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)}};
  for (int i = 0; i < 3; ++i)
    for (int k = 0; k < 3; ++k) R[i][k] = M[i][k], RS[i][k] = M[i][k] * s[k];
}

template <typename scalar_t>
std::vector<Camera<scalar_t>> load_cameras(const scalar_t* viewmats, const scalar_t* Ks, int64_t C, int64_t width,
                                           int64_t height) {
  std::vector<Camera<scalar_t>> cams;
  for (int64_t c = 0; c < C; ++c) cams.push_back(load_camera(viewmats, Ks, c, width, height));
  return cams;
}

// Runs fn(n, q / |q|, |q|, R, R diag(s)) for every Gaussian n, in blocks spread over the threads.
template <typename scalar_t, typename F>
void for_each_gaussian(int64_t N, const scalar_t* quats, const scalar_t* scales, const F& fn) {
  const int64_t block = 256;
  parallel_items((N + block - 1) / block, [&](int64_t b) {
    for (int64_t n = b * block; n < std::min(N, (b + 1) * block); ++n) {
      scalar_t qn[4], norm, R[3][3], RS[3][3];
      rotation_scaled(quats + n * 4, scales + n * 3, qn, norm, R, RS);
      fn(n, qn, norm, R, RS);
    }
  });
}

// The intermediates of one (camera, Gaussian) projection that the backward reuses.
template <typename scalar_t>
struct Projected {
  scalar_t p[3], zs, tx, ty, W[3][3], m0[3], m1[3], cov[3], det;
  bool x_clamped, y_clamped;
};

template <typename scalar_t>
Projected<scalar_t> project_one(const Camera<scalar_t>& cam, const scalar_t* mean, const scalar_t RS[3][3],
                                scalar_t eps2d) {
  Projected<scalar_t> o;
  for (int i = 0; i < 3; ++i)
    o.p[i] = cam.R[i][0] * mean[0] + cam.R[i][1] * mean[1] + cam.R[i][2] * mean[2] + cam.t[i];
  o.zs = std::max(o.p[2], static_cast<scalar_t>(1e-6));
  const scalar_t ux = o.p[0] / o.zs, uy = o.p[1] / o.zs;
  const scalar_t cx = std::min(std::max(ux, -cam.lim_x_neg), cam.lim_x_pos);
  const scalar_t cy = std::min(std::max(uy, -cam.lim_y_neg), cam.lim_y_pos);
  o.x_clamped = cx != ux, o.y_clamped = cy != uy;
  o.tx = o.zs * cx, o.ty = o.zs * cy;
  for (int i = 0; i < 3; ++i)
    for (int k = 0; k < 3; ++k) o.W[i][k] = cam.R[i][0] * RS[0][k] + cam.R[i][1] * RS[1][k] + cam.R[i][2] * RS[2][k];
  const scalar_t p0 = cam.fx / o.zs, p2 = cam.fx * o.tx / (o.zs * o.zs);
  const scalar_t q1 = cam.fy / o.zs, q2 = cam.fy * o.ty / (o.zs * o.zs);
  for (int k = 0; k < 3; ++k) o.m0[k] = p0 * o.W[0][k] - p2 * o.W[2][k], o.m1[k] = q1 * o.W[1][k] - q2 * o.W[2][k];
  o.cov[0] = o.m0[0] * o.m0[0] + o.m0[1] * o.m0[1] + o.m0[2] * o.m0[2] + eps2d;
  o.cov[1] = o.m0[0] * o.m1[0] + o.m0[1] * o.m1[1] + o.m0[2] * o.m1[2];
  o.cov[2] = o.m1[0] * o.m1[0] + o.m1[1] * o.m1[1] + o.m1[2] * o.m1[2] + eps2d;
  o.det = o.cov[0] * o.cov[2] - o.cov[1] * o.cov[1];
  return o;
}

template <typename scalar_t>
void project_forward_impl(const at::Tensor& means_t, const at::Tensor& quats_t, const at::Tensor& scales_t,
                          const at::Tensor& viewmats_t, const at::Tensor& Ks_t, int64_t width, int64_t height,
                          double near_plane, double far_plane, double eps2d, at::Tensor& means2d_t,
                          at::Tensor& conics_t, at::Tensor& depths_t, at::Tensor& boxes_t) {
  const int64_t N = means_t.size(0), C = viewmats_t.size(0);
  const scalar_t *means = means_t.data_ptr<scalar_t>(), *quats = quats_t.data_ptr<scalar_t>(),
                 *scales = scales_t.data_ptr<scalar_t>(), *viewmats = viewmats_t.data_ptr<scalar_t>(),
                 *Ks = Ks_t.data_ptr<scalar_t>();
  scalar_t *means2d = means2d_t.data_ptr<scalar_t>(), *conics = conics_t.data_ptr<scalar_t>(),
           *depths = depths_t.data_ptr<scalar_t>();
  int32_t* boxes = boxes_t.data_ptr<int32_t>();
  const auto cams = load_cameras(viewmats, Ks, C, width, height);
  for_each_gaussian(N, quats, scales, [&](int64_t n, const scalar_t qn[4], scalar_t norm, const scalar_t R[3][3],
                                          const scalar_t RS[3][3]) {
    for (int64_t c = 0; c < C; ++c) {
      const Projected<scalar_t> o = project_one(cams[c], means + n * 3, RS, static_cast<scalar_t>(eps2d));
      const int64_t cn = c * N + n;
      const scalar_t mx = cams[c].fx * o.p[0] / o.zs + cams[c].cx, my = cams[c].fy * o.p[1] / o.zs + cams[c].cy;
      means2d[cn * 2] = mx, means2d[cn * 2 + 1] = my;
      conics[cn * 3] = o.cov[2] / o.det, conics[cn * 3 + 1] = -o.cov[1] / o.det, conics[cn * 3 + 2] = o.cov[0] / o.det;
      depths[cn] = o.p[2];
      // The 3-sigma box of the larger eigenvalue, its discriminant floored at 0.1 (no gradient).
      const scalar_t mid = static_cast<scalar_t>(0.5) * (o.cov[0] + o.cov[2]);
      const scalar_t lam = mid + std::sqrt(std::max(mid * mid - o.det, static_cast<scalar_t>(0.1)));
      const scalar_t r = std::ceil(3 * std::sqrt(lam));
      auto clampi = [](scalar_t v, int64_t hi) {
        return static_cast<int32_t>(std::min<scalar_t>(std::max<scalar_t>(v, 0), static_cast<scalar_t>(hi)));
      };
      const bool visible = o.p[2] > near_plane && o.p[2] < far_plane && o.det > 0;
      int32_t* box = boxes + cn * 4;
      box[0] = clampi(std::floor(mx - r), width), box[2] = clampi(std::floor(my - r), height);
      box[1] = visible ? clampi(std::ceil(mx + r), width) : box[0];
      box[3] = visible ? clampi(std::ceil(my + r), height) : box[2];
    }
  });
}

template <typename scalar_t>
void project_backward_impl(const at::Tensor& means_t, const at::Tensor& quats_t, const at::Tensor& scales_t,
                           const at::Tensor& viewmats_t, const at::Tensor& Ks_t, int64_t width, int64_t height,
                           double eps2d, const at::Tensor& v_means2d_t, const at::Tensor& v_conics_t,
                           const at::Tensor& v_depths_t, at::Tensor& v_means_t, at::Tensor& v_quats_t,
                           at::Tensor& v_scales_t) {
  const int64_t N = means_t.size(0), C = viewmats_t.size(0);
  const scalar_t *means = means_t.data_ptr<scalar_t>(), *quats = quats_t.data_ptr<scalar_t>(),
                 *scales = scales_t.data_ptr<scalar_t>(), *viewmats = viewmats_t.data_ptr<scalar_t>(),
                 *Ks = Ks_t.data_ptr<scalar_t>(), *v_means2d = v_means2d_t.data_ptr<scalar_t>(),
                 *v_conics = v_conics_t.data_ptr<scalar_t>(), *v_depths = v_depths_t.data_ptr<scalar_t>();
  scalar_t *v_means = v_means_t.data_ptr<scalar_t>(), *v_quats = v_quats_t.data_ptr<scalar_t>(),
           *v_scales = v_scales_t.data_ptr<scalar_t>();
  const auto cams = load_cameras(viewmats, Ks, C, width, height);
  for_each_gaussian(N, quats, scales, [&](int64_t n, const scalar_t qn[4], scalar_t norm, const scalar_t R[3][3],
                                          const scalar_t RS[3][3]) {
    double v_mean[3] = {}, v_RS[3][3] = {};
    for (int64_t c = 0; c < C; ++c) {
      const Camera<scalar_t>& cam = cams[c];
      const Projected<scalar_t> o = project_one(cam, means + n * 3, RS, static_cast<scalar_t>(eps2d));
      const int64_t cn = c * N + n;
      const double vA = v_conics[cn * 3], vB = v_conics[cn * 3 + 1], vC = v_conics[cn * 3 + 2];
      const double vu = v_means2d[cn * 2], vv = v_means2d[cn * 2 + 1];
      if (vA == 0 && vB == 0 && vC == 0 && vu == 0 && vv == 0 && v_depths[cn] == 0) continue;
      // conic = (c, -b, a) / det with det = a c - b^2.
      const double a = o.cov[0], bb = o.cov[1], cc = o.cov[2], det = o.det, det2 = det * det;
      const double va = vA * (-cc * cc / det2) + vB * (bb * cc / det2) + vC * (-bb * bb / det2);
      const double vb = vA * (2 * bb * cc / det2) + vB * (-1 / det - 2 * bb * bb / det2) + vC * (2 * a * bb / det2);
      const double vc = vA * (-bb * bb / det2) + vB * (a * bb / det2) + vC * (-a * a / det2);
      // cov = (m0.m0 + eps, m0.m1, m1.m1 + eps).
      double v_m0[3], v_m1[3];
      for (int k = 0; k < 3; ++k) v_m0[k] = 2 * va * o.m0[k] + vb * o.m1[k], v_m1[k] = vb * o.m0[k] + 2 * vc * o.m1[k];
      // m0 = p0 W0 - p2 W2, m1 = q1 W1 - q2 W2.
      const double zs = o.zs, p0 = cam.fx / zs, p2 = cam.fx * o.tx / (zs * zs);
      const double q1 = cam.fy / zs, q2 = cam.fy * o.ty / (zs * zs);
      double v_W[3][3], v_p0 = 0, v_p2 = 0, v_q1 = 0, v_q2 = 0;
      for (int k = 0; k < 3; ++k) {
        v_W[0][k] = p0 * v_m0[k], v_W[1][k] = q1 * v_m1[k], v_W[2][k] = -p2 * v_m0[k] - q2 * v_m1[k];
        v_p0 += v_m0[k] * o.W[0][k], v_p2 -= v_m0[k] * o.W[2][k];
        v_q1 += v_m1[k] * o.W[1][k], v_q2 -= v_m1[k] * o.W[2][k];
      }
      double v_zs = -cam.fx / (zs * zs) * v_p0 - 2 * cam.fx * o.tx / (zs * zs * zs) * v_p2
                    - cam.fy / (zs * zs) * v_q1 - 2 * cam.fy * o.ty / (zs * zs * zs) * v_q2;
      const double v_tx = cam.fx / (zs * zs) * v_p2, v_ty = cam.fy / (zs * zs) * v_q2;
      double v_p[3] = {0, 0, v_depths[cn]};
      // tx = zs * clamp(x / zs): x itself inside the clamp, zs * limit outside it.
      if (o.x_clamped) v_zs += v_tx * (o.tx / zs); else v_p[0] += v_tx;
      if (o.y_clamped) v_zs += v_ty * (o.ty / zs); else v_p[1] += v_ty;
      // The 2D mean (fx x / zs + cx, fy y / zs + cy).
      v_p[0] += cam.fx / zs * vu, v_p[1] += cam.fy / zs * vv;
      v_zs -= cam.fx * o.p[0] / (zs * zs) * vu + cam.fy * o.p[1] / (zs * zs) * vv;
      if (o.p[2] >= 1e-6) v_p[2] += v_zs;  // zs = max(z, 1e-6)
      // p = R_cam m + t and W = R_cam RS.
      for (int j = 0; j < 3; ++j) {
        v_mean[j] += cam.R[0][j] * v_p[0] + cam.R[1][j] * v_p[1] + cam.R[2][j] * v_p[2];
        for (int k = 0; k < 3; ++k) v_RS[j][k] += cam.R[0][j] * v_W[0][k] + cam.R[1][j] * v_W[1][k] + cam.R[2][j] * v_W[2][k];
      }
    }
    // RS = R diag(s).
    double v_R[3][3];
    for (int k = 0; k < 3; ++k) {
      double vs = 0;
      for (int i = 0; i < 3; ++i) vs += v_RS[i][k] * R[i][k], v_R[i][k] = v_RS[i][k] * scales[n * 3 + k];
      v_scales[n * 3 + k] = static_cast<scalar_t>(vs);
    }
    // R(qn), then qn = q / |q|.
    const double w = qn[0], x = qn[1], y = qn[2], z = qn[3];
    const double dw = 2 * (-z * v_R[0][1] + y * v_R[0][2] + z * v_R[1][0] - x * v_R[1][2] - y * v_R[2][0] + x * v_R[2][1]);
    const double dx = 2 * (y * v_R[0][1] + z * v_R[0][2] + y * v_R[1][0] - 2 * x * v_R[1][1] - w * v_R[1][2]
                           + z * v_R[2][0] + w * v_R[2][1] - 2 * x * v_R[2][2]);
    const double dy = 2 * (-2 * y * v_R[0][0] + x * v_R[0][1] + w * v_R[0][2] + x * v_R[1][0] + z * v_R[1][2]
                           - w * v_R[2][0] + z * v_R[2][1] - 2 * y * v_R[2][2]);
    const double dz = 2 * (-2 * z * v_R[0][0] - w * v_R[0][1] + x * v_R[0][2] + w * v_R[1][0] - 2 * z * v_R[1][1]
                           + y * v_R[1][2] + x * v_R[2][0] + y * v_R[2][1]);
    const double dq[4] = {dw, dx, dy, dz};
    const double along = w * dw + x * dx + y * dy + z * dz;
    for (int k = 0; k < 4; ++k) v_quats[n * 4 + k] = static_cast<scalar_t>((dq[k] - qn[k] * along) / norm);
    for (int j = 0; j < 3; ++j) v_means[n * 3 + j] = static_cast<scalar_t>(v_mean[j]);
  });
}

void check_inputs(const std::vector<at::Tensor>& floats) {
  for (const auto& t : floats) {
    TORCH_CHECK(t.device().is_cpu() && t.is_contiguous(), "native rasteriser: inputs must be contiguous CPU tensors");
    TORCH_CHECK(t.scalar_type() == floats[0].scalar_type(), "native rasteriser: float inputs must share one dtype");
  }
}

void check_index(const at::Tensor& t, at::ScalarType type) {
  TORCH_CHECK(t.scalar_type() == type && t.is_contiguous(), "native rasteriser: index tensors must be contiguous");
}

}  // namespace

// Returns (colors [C, H, W, D], alphas [C, H, W, 1], final transmittance [C, H, W] float64,
// last contributing entry per pixel [C, H, W] int32 (-1: none), tile offsets, tile entries).
std::vector<at::Tensor> forward(const at::Tensor& means2d, const at::Tensor& conics, const at::Tensor& depths,
                                const at::Tensor& opacities, const at::Tensor& colors, const at::Tensor& boxes,
                                const at::Tensor& order, int64_t width, int64_t height, bool with_depth,
                                double alpha_min, double alpha_max, double t_min) {
  check_inputs({means2d, conics, depths, opacities, colors});
  check_index(boxes, at::kInt), check_index(order, at::kLong);
  const int64_t C = means2d.size(0);
  const Bins bins = bin_tiles(boxes, order, (width + TILE - 1) / TILE, (height + TILE - 1) / TILE);
  auto out = at::empty({C, height, width, with_depth ? 4 : 3}, means2d.options());
  auto alpha = at::empty({C, height, width, 1}, means2d.options());
  auto t_final = at::empty({C, height, width}, means2d.options().dtype(at::kDouble));
  auto last = at::empty({C, height, width}, means2d.options().dtype(at::kInt));
  AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "native_rasterizer_forward", [&] {
    forward_impl<scalar_t>(means2d, conics, depths, opacities, colors, boxes, bins, width, height, with_depth,
                           Constants{alpha_min, alpha_max, t_min}, out, alpha, t_final, last);
  });
  return {out, alpha, t_final, last, bins.offsets, bins.entries};
}

// Returns the gradients of (means2d [C, N, 2], conics [C, N, 3], depths [C, N], opacities [N],
// colors [N, 3]) given those of the forward's colors and alphas.
std::vector<at::Tensor> backward(const at::Tensor& means2d, const at::Tensor& conics, const at::Tensor& depths,
                                 const at::Tensor& opacities, const at::Tensor& colors, const at::Tensor& boxes,
                                 const at::Tensor& offsets, const at::Tensor& entries, const at::Tensor& out,
                                 const at::Tensor& alpha, const at::Tensor& t_final, const at::Tensor& last,
                                 const at::Tensor& v_out, const at::Tensor& v_alpha, int64_t width, int64_t height,
                                 double alpha_min, double alpha_max, double t_min) {
  check_inputs({means2d, conics, depths, opacities, colors, out, alpha, v_out, v_alpha});
  check_index(boxes, at::kInt), check_index(offsets, at::kLong), check_index(entries, at::kInt);
  const int64_t C = means2d.size(0), N = means2d.size(1), E = entries.size(0);
  auto entry_grads = at::empty({E, ENTRY_GRADS}, means2d.options().dtype(at::kDouble));
  AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "native_rasterizer_backward", [&] {
    backward_impl<scalar_t>(means2d, conics, depths, opacities, colors, boxes, offsets, entries, out, alpha,
                            t_final, last, v_out, v_alpha, width, height, Constants{alpha_min, alpha_max, t_min},
                            entry_grads);
  });
  // Sum the per-entry gradients per Gaussian, camera by camera, in entry order.
  auto v_means2d = at::zeros({C, N, 2}, at::kDouble), v_conics = at::zeros({C, N, 3}, at::kDouble);
  auto v_depths = at::zeros({C, N}, at::kDouble), v_opacities = at::zeros({N}, at::kDouble);
  auto v_colors = at::zeros({N, 3}, at::kDouble);
  double *vm = v_means2d.data_ptr<double>(), *vc = v_conics.data_ptr<double>(), *vd = v_depths.data_ptr<double>(),
         *vo = v_opacities.data_ptr<double>(), *vcol = v_colors.data_ptr<double>();
  const double* eg = entry_grads.data_ptr<double>();
  const int64_t* off = offsets.data_ptr<int64_t>();
  const int32_t* ent = entries.data_ptr<int32_t>();
  const int64_t tiles = (offsets.size(0) - 1) / C;
  for (int64_t c = 0; c < C; ++c)
    for (int64_t e = off[c * tiles]; e < off[(c + 1) * tiles]; ++e) {
      const int64_t g = ent[e], cg = c * N + g;
      const double* x = eg + e * ENTRY_GRADS;
      vm[cg * 2] += x[0], vm[cg * 2 + 1] += x[1];
      vc[cg * 3] += x[2], vc[cg * 3 + 1] += x[3], vc[cg * 3 + 2] += x[4];
      vo[g] += x[5];
      vcol[g * 3] += x[6], vcol[g * 3 + 1] += x[7], vcol[g * 3 + 2] += x[8];
      vd[cg] += x[9];
    }
  const auto dtype = means2d.scalar_type();
  return {v_means2d.to(dtype), v_conics.to(dtype), v_depths.to(dtype), v_opacities.to(dtype), v_colors.to(dtype)};
}


// Returns (means2d [C, N, 2], conics [C, N, 3], depths [C, N], boxes [C, N, 4] int32, order [C, N]
// int64: each camera's Gaussians by depth, stable).
std::vector<at::Tensor> project(const at::Tensor& means, const at::Tensor& quats, const at::Tensor& scales,
                                const at::Tensor& viewmats, const at::Tensor& Ks, int64_t width, int64_t height,
                                double near_plane, double far_plane, double eps2d) {
  check_inputs({means, quats, scales, viewmats, Ks});
  const int64_t N = means.size(0), C = viewmats.size(0);
  auto means2d = at::empty({C, N, 2}, means.options()), conics = at::empty({C, N, 3}, means.options());
  auto depths = at::empty({C, N}, means.options()), boxes = at::empty({C, N, 4}, means.options().dtype(at::kInt));
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "native_rasterizer_project", [&] {
    project_forward_impl<scalar_t>(means, quats, scales, viewmats, Ks, width, height, near_plane, far_plane, eps2d,
                                   means2d, conics, depths, boxes);
  });
  auto order = at::empty({C, N}, means.options().dtype(at::kLong));
  int64_t* ord = order.data_ptr<int64_t>();
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "native_rasterizer_order", [&] {
    const scalar_t* z = depths.data_ptr<scalar_t>();
    parallel_items(C, [&](int64_t c) {
      int64_t* o = ord + c * N;
      for (int64_t n = 0; n < N; ++n) o[n] = n;
      std::stable_sort(o, o + N, [&](int64_t i, int64_t j) { return z[c * N + i] < z[c * N + j]; });
    });
  });
  return {means2d, conics, depths, boxes, order};
}

// Returns the gradients of (means [N, 3], quats [N, 4], scales [N, 3]) given those of project()'s
// means2d, conics and depths.
std::vector<at::Tensor> project_backward(const at::Tensor& means, const at::Tensor& quats, const at::Tensor& scales,
                                         const at::Tensor& viewmats, const at::Tensor& Ks, int64_t width,
                                         int64_t height, double eps2d, const at::Tensor& v_means2d,
                                         const at::Tensor& v_conics, const at::Tensor& v_depths) {
  check_inputs({means, quats, scales, viewmats, Ks, v_means2d, v_conics, v_depths});
  auto v_means = at::empty_like(means), v_quats = at::empty_like(quats), v_scales = at::empty_like(scales);
  AT_DISPATCH_FLOATING_TYPES(means.scalar_type(), "native_rasterizer_project_backward", [&] {
    project_backward_impl<scalar_t>(means, quats, scales, viewmats, Ks, width, height, eps2d, v_means2d, v_conics,
                                    v_depths, v_means, v_quats, v_scales);
  });
  return {v_means, v_quats, v_scales};
}

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("project", &project, "EWA projection of Gaussians into C cameras (CPU)");
  m.def("project_backward", &project_backward, "Gradients of the projection (CPU)");
  m.def("forward", &forward, "Composite projected Gaussians into C views (CPU)");
  m.def("backward", &backward, "Gradients of the composite (CPU)");
}
