// Tile-based CPU compositing of projected 3D Gaussians, forward and backward.
//
// The native half of physmani_ms.world_model.native_rasterizer (see its docstring for the
// conventions). Python projects the Gaussians (2D means, conics, camera depths, pixel boxes,
// per-camera depth order); this file bins them into 16x16 tiles, composites each tile front to
// back, and runs the backward back to front from the saved final transmittance, as gsplat's
// rasterize_to_pixels does on the GPU.
//
// Shapes (C cameras, N Gaussians, D = 3 colour channels, 4 with expected depth):
//   means2d [C, N, 2] px, conics [C, N, 3] (A, B, C of the inverse 2D covariance),
//   depths [C, N] camera z (m), opacities [N], colors [N, 3],
//   boxes [C, N, 4] int32 pixel box (x0, x1, y0, y1), half-open, empty where not visible,
//   order [C, N] int64 Gaussians of each camera sorted by depth (ties by index).
// Pixel (px, py) has its centre at (px + 0.5, py + 0.5); a pair (pixel, Gaussian) is evaluated
// only where the pixel lies inside the Gaussian's box.
//
// Work items are (camera, tile); threads take them from a shared counter. Each item writes only
// its own pixels, and in the backward its own slice of per-entry gradients, which are summed per
// Gaussian afterwards in a fixed order: results do not depend on the number of threads.

#include <torch/extension.h>

#include <ATen/Parallel.h>

#include <algorithm>
#include <atomic>
#include <thread>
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
// each taking the next item from a shared counter. Plain std::thread: no OpenMP runtime is linked.
template <typename F>
void parallel_items(int64_t n, const F& fn) {
  std::atomic<int64_t> next{0};
  auto work = [&] {
    for (int64_t item = next++; item < n; item = next++) fn(item);
  };
  const int64_t workers = std::max<int64_t>(1, std::min<int64_t>(at::get_num_threads(), n));
  std::vector<std::thread> threads;
  for (int64_t t = 1; t < workers; ++t) threads.emplace_back(work);
  work();
  for (auto& t : threads) t.join();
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

// The pixels of row py, within [x0, x1), where this splat can reach alpha >= alpha_min: the
// row's chord of the ellipse sigma <= log(opacity / alpha_min), widened by a relative margin and
// a pixel on each side, so that it only skips pairs that the exact test would drop. Returns
// false where the row (or the whole splat, opacity < alpha_min) has none.
template <typename scalar_t>
inline bool row_span(const Splat<scalar_t>& s, double alpha_min, int64_t py, int64_t x0, int64_t x1,
                     int64_t& lo, int64_t& hi) {
  if (s.opacity < alpha_min) return false;  // alpha <= opacity everywhere
  const double cut = std::log(static_cast<double>(s.opacity) / alpha_min);
  const double reach = cut + 1e-4 * (1.0 + cut);
  const double A = s.A, B = s.B, Cc = s.Cc, dy = py + 0.5 - static_cast<double>(s.my);
  // 0.5 A dx^2 + B dy dx + 0.5 C dy^2 <= reach, solved for dx (A > 0 for a visible splat).
  const double disc = (B * B - A * Cc) * dy * dy + 2.0 * A * reach;
  if (!(A > 0)) {  // not an ellipse: leave every pixel to the exact test
    lo = x0, hi = x1;
    return true;
  }
  if (disc < 0) return false;
  const double root = std::sqrt(disc), centre = static_cast<double>(s.mx) - 0.5 - B * dy / A;
  lo = std::max<int64_t>(x0, static_cast<int64_t>(std::floor(centre - root / A)) - 1);
  hi = std::min<int64_t>(x1, static_cast<int64_t>(std::ceil(centre + root / A)) + 2);
  return lo < hi;
}

// sigma = 0.5 (A dx^2 + C dy^2) + B dx dy, with (dx, dy) = pixel centre - mean.
template <typename scalar_t>
inline scalar_t splat_sigma(const Splat<scalar_t>& s, int64_t px, int64_t py, scalar_t& dx, scalar_t& dy) {
  dx = static_cast<scalar_t>(px + 0.5) - s.mx;
  dy = static_cast<scalar_t>(py + 0.5) - s.my;
  return static_cast<scalar_t>(0.5) * (s.A * (dx * dx) + s.Cc * (dy * dy)) + s.B * dx * dy;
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
      const int64_t x0 = std::max<int64_t>(s.x0, ox), x1 = std::min<int64_t>(s.x1, ox + tw);
      const int64_t y0 = std::max<int64_t>(s.y0, oy), y1 = std::min<int64_t>(s.y1, oy + th);
      int64_t lo, hi;
      for (int64_t py = y0; py < y1; ++py) {
        if (!row_span(s, k.alpha_min, py, x0, x1, lo, hi)) continue;
        for (int64_t px = lo; px < hi; ++px) {
          const int64_t i = (py - oy) * TILE + (px - ox);
          if (done[i]) continue;
          scalar_t dx, dy;
          const scalar_t sigma = splat_sigma(s, px, py, dx, dy);
          if (sigma < 0) continue;
          const scalar_t alpha = std::min(static_cast<scalar_t>(k.alpha_max), s.opacity * std::exp(-sigma));
          if (alpha < static_cast<scalar_t>(k.alpha_min)) continue;
          const double next_T = T[i] * (1.0 - static_cast<double>(alpha));
          if (next_T <= k.t_min) {  // exclusive, as gsplat: this pair and all behind it are dropped
            done[i] = true;
            --remaining;
            continue;
          }
          const double w = static_cast<double>(alpha) * T[i];
          acc[i][0] += w * s.color[0];
          acc[i][1] += w * s.color[1];
          acc[i][2] += w * s.color[2];
          acc[i][3] += w;
          acc[i][4] += w * s.z;
          T[i] = next_T;
          last[i] = static_cast<int32_t>(e - begin);
        }
      }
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
      const int64_t x0 = std::max<int64_t>(s.x0, ox), x1 = std::min<int64_t>(s.x1, ox + tw);
      const int64_t y0 = std::max<int64_t>(s.y0, oy), y1 = std::min<int64_t>(s.y1, oy + th);
      double g[ENTRY_GRADS] = {};
      int64_t lo, hi;
      for (int64_t py = y0; py < y1; ++py) {
        if (!row_span(s, k.alpha_min, py, x0, x1, lo, hi)) continue;
        for (int64_t px = lo; px < hi; ++px) {
          const int64_t i = (py - oy) * TILE + (px - ox);
          if (position > last[i]) continue;
          scalar_t dx, dy;
          const scalar_t sigma = splat_sigma(s, px, py, dx, dy);
          if (sigma < 0) continue;
          const scalar_t vis = std::exp(-sigma), raw = s.opacity * vis;
          const scalar_t alpha = std::min(static_cast<scalar_t>(k.alpha_max), raw);
          if (alpha < static_cast<scalar_t>(k.alpha_min)) continue;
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
        }
      }
      std::copy(g, g + ENTRY_GRADS, entry_grads + e * ENTRY_GRADS);
    }
  });
}

Constants constants(double alpha_min, double alpha_max, double t_min) { return {alpha_min, alpha_max, t_min}; }

void check_inputs(const std::vector<at::Tensor>& floats, const at::Tensor& boxes, const at::Tensor& order) {
  for (const auto& t : floats) {
    TORCH_CHECK(t.device().is_cpu() && t.is_contiguous(), "native rasteriser: inputs must be contiguous CPU tensors");
    TORCH_CHECK(t.scalar_type() == floats[0].scalar_type(), "native rasteriser: float inputs must share one dtype");
  }
  TORCH_CHECK(boxes.scalar_type() == at::kInt && boxes.is_contiguous(), "native rasteriser: boxes must be contiguous int32");
  TORCH_CHECK(order.scalar_type() == at::kLong && order.is_contiguous(), "native rasteriser: order must be contiguous int64");
}

}  // namespace

// Returns (colors [C, H, W, D], alphas [C, H, W, 1], final transmittance [C, H, W] float64,
// last contributing entry per pixel [C, H, W] int32 (-1: none), tile offsets, tile entries).
std::vector<at::Tensor> forward(const at::Tensor& means2d, const at::Tensor& conics, const at::Tensor& depths,
                                const at::Tensor& opacities, const at::Tensor& colors, const at::Tensor& boxes,
                                const at::Tensor& order, int64_t width, int64_t height, bool with_depth,
                                double alpha_min, double alpha_max, double t_min) {
  check_inputs({means2d, conics, depths, opacities, colors}, boxes, order);
  const int64_t C = means2d.size(0);
  const Bins bins = bin_tiles(boxes, order, (width + TILE - 1) / TILE, (height + TILE - 1) / TILE);
  auto out = at::empty({C, height, width, with_depth ? 4 : 3}, means2d.options());
  auto alpha = at::empty({C, height, width, 1}, means2d.options());
  auto t_final = at::empty({C, height, width}, means2d.options().dtype(at::kDouble));
  auto last = at::empty({C, height, width}, means2d.options().dtype(at::kInt));
  AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "native_rasterizer_forward", [&] {
    forward_impl<scalar_t>(means2d, conics, depths, opacities, colors, boxes, bins, width, height, with_depth,
                           constants(alpha_min, alpha_max, t_min), out, alpha, t_final, last);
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
  check_inputs({means2d, conics, depths, opacities, colors, out, alpha, v_out, v_alpha}, boxes, offsets);
  const int64_t C = means2d.size(0), N = means2d.size(1), E = entries.size(0);
  auto entry_grads = at::empty({E, ENTRY_GRADS}, means2d.options().dtype(at::kDouble));
  AT_DISPATCH_FLOATING_TYPES(means2d.scalar_type(), "native_rasterizer_backward", [&] {
    backward_impl<scalar_t>(means2d, conics, depths, opacities, colors, boxes, offsets, entries, out, alpha,
                            t_final, last, v_out, v_alpha, width, height, constants(alpha_min, alpha_max, t_min),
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

PYBIND11_MODULE(TORCH_EXTENSION_NAME, m) {
  m.def("forward", &forward, "Composite projected Gaussians into C views (CPU)");
  m.def("backward", &backward, "Gradients of the composite (CPU)");
}
