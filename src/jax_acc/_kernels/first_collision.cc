// The first colliding stage of every tree branch as one fused CPU kernel (XLA FFI).
//
// The same test as jax_acc/collision.py, formula for formula and in float32 (each box in each
// state's unit-disc frame; the paper's 9-point test or the exact ellipse-box overlap), on the
// tree states XLA computed, but only as far as it has to go: a branch stops at its first
// colliding stage, and a box whose bounding circle cannot reach the ego ellipse's bounding
// circle around a state is not tested at that state. jax_acc/safe_progress.py turns the first
// stage into the branch's safe progress. collision.collision_matrix, which XLA evaluates for
// every state-box pair, stays the reference (and gives the full matrix where it is asked for).
//
// Entry points: JaxAccFirstCollision, an XLA FFI handler (registered by
// jax_acc/collision_kernel.py), and jax_acc_first_collision_batch, plain C.

#include <algorithm>
#include <cmath>
#include <cstdint>

#include "xla/ffi/api/ffi.h"
#include "parallel_for.h"

namespace {

constexpr int kBoxFields = 5;   // x, y, yaw, length, width
constexpr int kMaxBoxes = 64;

// A box in the tree's frame, with what collision._parallelograms computes once per box.
struct Box {
  float x, y, c, s, l_a, l_b, w_a, w_b;
  float cull2;   // squared distance beyond which no state can touch it
};

// Squared distance from the origin to the segment p + t d, t in [0, 1]
// (collision._segment_dist2).
inline float SegmentDist2(float px, float py, float dx, float dy) {
  const float dd = dx * dx + dy * dy;
  float t = -(px * dx + py * dy) / (dd > 0.f ? dd : 1.f);
  t = std::min(std::max(t, 0.f), 1.f);
  const float qx = px + t * dx, qy = py + t * dy;
  return qx * qx + qy * qy;
}

// Whether the state (x, y, cos/sin of its heading) collides with the box: collision.py's
// _parallelograms, then _point_test or _exact_test, the same operations in the same order.
inline bool Collides(float x, float y, float ct, float st, const Box& b, float inv_a,
                     float inv_b, bool exact) {
  const float dx = b.x - x, dy = b.y - y;
  const float cx = (ct * dx + st * dy) * inv_a;
  const float cy = (ct * dy - st * dx) * inv_b;
  const float cphi = b.c * ct + b.s * st;
  const float sphi = b.s * ct - b.c * st;
  const float ux = b.l_a * cphi, uy = b.l_b * sphi, wx = -b.w_a * sphi, wy = b.w_b * cphi;
  if (!exact) {
    const float px[3] = {cx - ux, cx, cx + ux}, py[3] = {cy - uy, cy, cy + uy};
    for (int i = 0; i < 3; ++i) {
      const float qx[3] = {px[i] - wx, px[i], px[i] + wx}, qy[3] = {py[i] - wy, py[i], py[i] + wy};
      for (int j = 0; j < 3; ++j)
        if (qx[j] * qx[j] + qy[j] * qy[j] < 1.f) return true;
    }
    return false;
  }
  const float det = ux * wy - uy * wx;
  const float s_num = wx * cy - wy * cx, t_num = uy * cx - ux * cy;
  if (std::fabs(s_num) <= std::fabs(det) && std::fabs(t_num) <= std::fabs(det) && det != 0.f)
    return true;
  const float d2 = std::min(
      std::min(SegmentDist2(cx + ux - wx, cy + uy - wy, 2 * wx, 2 * wy),
               SegmentDist2(cx - ux - wx, cy - uy - wy, 2 * wx, 2 * wy)),
      std::min(SegmentDist2(cx - ux + wx, cy - uy + wy, 2 * ux, 2 * uy),
               SegmentDist2(cx - ux - wx, cy - uy - wy, 2 * ux, 2 * uy)));
  return d2 < 1.f;
}

// One scene: x, y (M, N1), heading (M, N1, 2) [cos, sin], boxes (K, 5), valid (K,), axes
// [a, b]; writes first (M,): the first colliding stage of each branch, N1 where none.
void SolveScene(int m, int n1, int k, const float* x, const float* y, const float* heading,
                const float* boxes, const int32_t* valid, const float* axes, bool exact,
                int32_t* first) {
  const float a = axes[0], b = axes[1];
  const float inv_a = 1.f / a, inv_b = 1.f / b;
  // Every point of a colliding box lies within the ellipse, so within max(a, b) of the state:
  // the box's centre lies within max(a, b) + its half diagonal. Culling keeps a margin of 1e-3
  // relative (float32 rounds these distances at 1e-7), so it never drops a collision.
  const float outer = std::max(a, b);
  Box box[kMaxBoxes];
  int count = 0;
  for (int j = 0; j < k; ++j) {
    if (!valid[j]) continue;
    const float* q = boxes + kBoxFields * j;
    const float half_l = 0.5f * q[3], half_w = 0.5f * q[4];
    Box& bx = box[count++];
    bx.x = q[0]; bx.y = q[1];
    bx.c = std::cos(q[2]); bx.s = std::sin(q[2]);
    bx.l_a = half_l * inv_a; bx.l_b = half_l * inv_b;
    bx.w_a = half_w * inv_a; bx.w_b = half_w * inv_b;
    const float reach = (outer + std::sqrt(half_l * half_l + half_w * half_w)) * 1.001f + 1e-6f;
    bx.cull2 = std::isfinite(reach) ? reach * reach : INFINITY;
  }
  for (int br = 0; br < m; ++br) {
    int hit = n1;
    for (int i = 0; i < n1 && hit == n1; ++i) {
      const int e = br * n1 + i;
      const float sx = x[e], sy = y[e], ct = heading[2 * e], st = heading[2 * e + 1];
      for (int j = 0; j < count; ++j) {
        const float dx = box[j].x - sx, dy = box[j].y - sy;
        if (!(dx * dx + dy * dy <= box[j].cull2)) continue;   // far (NaN: no collision, as in JAX)
        if (Collides(sx, sy, ct, st, box[j], inv_a, inv_b, exact)) {
          hit = i;
          break;
        }
      }
    }
    first[br] = hit;
  }
}

void SolveRange(int64_t begin, int64_t end, int m, int n1, int k, const float* x,
                const float* y, const float* heading, const float* boxes, const int32_t* valid,
                const float* axes, bool exact, int32_t* first) {
  const int64_t states = int64_t(m) * n1;
  for (int64_t s = begin; s < end; ++s)
    SolveScene(m, n1, k, x + s * states, y + s * states, heading + 2 * s * states,
               boxes + s * k * kBoxFields, valid + s * k, axes + 2 * s, exact, first + s * m);
}

}  // namespace

extern "C" {

// Plain C entry (ctypes): x, y (B, M, N1), heading (B, M, N1, 2), boxes (B, K, 5), valid
// (B, K), axes (B, 2); writes first (B, M).
void jax_acc_first_collision_batch(int64_t batch, int m, int n1, int k, const float* x,
                                   const float* y, const float* heading, const float* boxes,
                                   const int32_t* valid, const float* axes, int exact,
                                   int32_t* first) {
  if (k > kMaxBoxes) return;
  SolveRange(0, batch, m, n1, k, x, y, heading, boxes, valid, axes, exact != 0, first);
}

}  // extern "C"

namespace ffi = xla::ffi;

// XLA FFI handler. Operands, with any number of leading batch dimensions: x (..., M, N1),
// y (..., M, N1), heading (..., M, N1, 2), boxes (..., K, 5), valid (..., K) int32, axes
// (..., 2). Result: first (..., M) int32. Attribute: exact (0: the point test). The batch is
// split over XLA's intra-op thread pool.
static ffi::Error FirstCollisionImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> x,
                                     ffi::Buffer<ffi::F32> y, ffi::Buffer<ffi::F32> heading,
                                     ffi::Buffer<ffi::F32> boxes, ffi::Buffer<ffi::S32> valid,
                                     ffi::Buffer<ffi::F32> axes,
                                     ffi::ResultBuffer<ffi::S32> first, int32_t exact) {
  const auto xd = x.dimensions(), bd = boxes.dimensions();
  if (xd.size() < 2 || bd.size() < 2 || bd.back() != kBoxFields)
    return ffi::Error::InvalidArgument("jax_acc first collision: bad operand ranks");
  const int n1 = int(xd[xd.size() - 1]), m = int(xd[xd.size() - 2]);
  const int k = int(bd[bd.size() - 2]);
  if (k > kMaxBoxes)
    return ffi::Error::InvalidArgument("jax_acc first collision: more than 64 obstacle slots");
  const int64_t states = int64_t(m) * n1;
  const int64_t batch = states ? int64_t(x.element_count()) / states : 0;
  if (int64_t(y.element_count()) != batch * states ||
      int64_t(heading.element_count()) != 2 * batch * states ||
      int64_t(boxes.element_count()) != batch * k * kBoxFields ||
      int64_t(valid.element_count()) != batch * k || int64_t(axes.element_count()) != 2 * batch)
    return ffi::Error::InvalidArgument("jax_acc first collision: operand sizes do not match");
  jax_acc::ParallelFor(pool, batch, [&](int64_t s0, int64_t s1) {
    SolveRange(s0, s1, m, n1, k, x.typed_data(), y.typed_data(), heading.typed_data(),
               boxes.typed_data(), valid.typed_data(), axes.typed_data(), exact != 0,
               first->typed_data());
  });
  return ffi::Error::Success();
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxAccFirstCollision, FirstCollisionImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()   // x
                                  .Arg<ffi::Buffer<ffi::F32>>()   // y
                                  .Arg<ffi::Buffer<ffi::F32>>()   // heading
                                  .Arg<ffi::Buffer<ffi::F32>>()   // boxes
                                  .Arg<ffi::Buffer<ffi::S32>>()   // valid
                                  .Arg<ffi::Buffer<ffi::F32>>()   // axes
                                  .Ret<ffi::Buffer<ffi::S32>>()   // first
                                  .Attr<int32_t>("exact"));
