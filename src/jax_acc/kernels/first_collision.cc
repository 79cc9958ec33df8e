// The trajectory tree and the first colliding stage of each of its branches as one fused CPU
// kernel (XLA FFI).
//
// Per scene: the tree of jax_acc/core/tree.py (the same recursion in float32: steering angles
// clipped at +-delta_max, the braking speed profile with its floor, the slip angle in closed
// form, forward Euler, here summed stage by stage), 8 branches per SIMD lane group with a
// polynomial sine and cosine; then the test of jax_acc/core/collision.py, formula for formula in
// float32 (each box in each state's unit-disc frame; the paper's 9-point test or the exact
// ellipse-box overlap), but only as far as it has to go: a branch stops at its first colliding
// stage, and a box whose bounding circle cannot reach the ego ellipse's bounding circle around
// a state is not tested at that state (nor at any state of a block of 16 stages whose bounding
// rectangle it cannot reach). Moving obstacles: the kernel sweeps each box over each stage's
// window of times (prediction.swept_boxes, formula for formula in float32, the sines and
// cosines 8 stages at a time) and checks the stage against those rectangles, each slot with its
// own choice of test (the exact one for moving boxes); or it takes one set of boxes per stage
// as given (explicit predictions, swept by prediction.explicit_swept_boxes). The kernel returns
// each branch's first colliding stage and whether every state of the tree, mapped into the world
// frame, is finite; jax_acc/core/safe_progress.py turns the first stage into the branch's safe
// progress. Its second handler (JaxAccTreeFull) also writes the tree and every state's
// collision (all states tested, no early stop), for the filter's tree and collision outputs.
// tree.build_tree and collision.collision_matrix stay the reference.
//
// Entry points: JaxAccTreeFirstCollision and JaxAccTreeFull, XLA FFI handlers (registered by
// jax_acc/kernels/first_collision.py); plain C: jax_acc_tree_first_collision_batch (the same),
// jax_acc_tree_full_batch (the second handler's computation),
// jax_acc_tree_batch (the tree alone, for tests), jax_acc_first_collision_batch (the collision
// search on given tree states and per-stage boxes, for tests) and jax_acc_swept_boxes_batch
// (the swept rectangles, for tests).

#include <algorithm>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <vector>

#if defined(__AVX__)
#include <immintrin.h>
#endif

#include "xla/ffi/api/ffi.h"
#include "parallel_for.h"

namespace {

constexpr int kBoxFields = 5;   // x, y, yaw, length, width
constexpr int kMaxBoxes = 64;
constexpr int kPoseFields = 3;  // x0, y0, theta0: the scene's pose in the world frame
constexpr int kLanes = 8;

// Per-scene parameters, in jax_acc/kernels/first_collision.py's PARAM_FIELDS order.
enum Param { kA, kB, kLr, kSlipRatio, kDeltaMax, kRateMax, kTs, kSpeedFloor, kHorizon, kParams };

typedef float V __attribute__((vector_size(4 * kLanes)));
typedef int32_t VI __attribute__((vector_size(4 * kLanes)));

inline V Splat(float x) { return V{} + x; }
// NaN-propagating, as jnp.minimum / jnp.maximum / jnp.clip (and velocity_qp.cc's Lanes).
inline V Max(V a, V b) { return a != a ? a : (a > b ? a : b); }
inline V Min(V a, V b) { return a != a ? a : (a < b ? a : b); }
inline VI Finite(V x) { V z = x - x; return z == z; }   // inf - inf and NaN are NaN

// 1/sqrt(x) for x > 0: the hardware estimate (12 bits) and one Newton step (a few ulp; the
// tree's tests against the float64 loop bound its effect); 1/std::sqrt without AVX.
inline V Rsqrt(V x) {
#if defined(__AVX__)
  const V r = (V)_mm256_rsqrt_ps((__m256)x);
  return r * (1.5f - 0.5f * x * r * r);
#else
  V r;
  for (int l = 0; l < kLanes; ++l) r[l] = 1.f / std::sqrt(x[l]);
  return r;
#endif
}

// Whether any lane of the mask is set.
inline bool AnyLane(VI mask) {
#if defined(__AVX__)
  return _mm256_movemask_ps((__m256)mask) != 0;
#else
  bool any = false;
  for (int l = 0; l < kLanes; ++l) any |= mask[l] != 0;
  return any;
#endif
}

// sin and cos of 8 angles: Cody-Waite reduction by pi/4 (three parts) and Cephes' minimax
// polynomials on [-pi/4, pi/4], about 1 ulp for |x| <= 8192; lanes beyond that, or not
// finite, take std::sin / std::cos.
inline void SinCos(V x, V* s, V* c) {
  const V ax = x < 0.f ? -x : x;
  const V q = ax * 1.27323954473516f;   // 4/pi
  if (!AnyLane(~(q < 1.f))) {           // every |x| < pi/4: j = 0, no reduction (same values)
    const V zz = x * x;
    *s = ((-1.9515295891e-4f * zz + 8.3321608736e-3f) * zz - 1.6666654611e-1f) * zz * x + x;
    *c = ((2.443315711809948e-5f * zz - 1.388731625493765e-3f) * zz + 4.166664568298827e-2f)
             * zz * zz - 0.5f * zz + 1.f;
    return;
  }
  VI j = __builtin_convertvector(q, VI);
  j = (j + 1) & ~1;
  const V y = __builtin_convertvector(j, V);
  const V z = ((ax - y * 0.78515625f) - y * 2.4187564849853515625e-4f) - y * 3.77489497744594108e-8f;
  const V zz = z * z;
  const V ps = ((-1.9515295891e-4f * zz + 8.3321608736e-3f) * zz - 1.6666654611e-1f) * zz * z + z;
  const V pc = ((2.443315711809948e-5f * zz - 1.388731625493765e-3f) * zz + 4.166664568298827e-2f)
                   * zz * zz - 0.5f * zz + 1.f;
  const VI swap = (j & 2) != 0;
  V sv = swap ? pc : ps, cv = swap ? ps : pc;
  const VI neg_s = ((j & 4) != 0) ^ (x < 0.f);
  const VI neg_c = ((j - 2) & 4) == 0;
  sv = neg_s ? -sv : sv;
  cv = neg_c ? -cv : cv;
  const VI slow = ~(ax <= 8192.f);
  if (AnyLane(slow))
    for (int l = 0; l < kLanes; ++l)
      if (slow[l]) { sv[l] = std::sin(x[l]); cv[l] = std::cos(x[l]); }
  *s = sv;
  *c = cv;
}

inline V Load(const float* p) { V v; std::memcpy(&v, p, sizeof(V)); return v; }
inline VI LoadI(const int32_t* p) { VI v; std::memcpy(&v, p, sizeof(VI)); return v; }
inline void Store(float* p, V v) { std::memcpy(p, &v, sizeof(V)); }

// One scene's tree, branch-minor: the state (branch br, stage i) at e = i * M + br. The arrays
// run to a multiple of kLanes; the entries past the last state are computed and ignored.
struct Tree {
  int m, n1, size;
  std::vector<float> stage, branch;   // i and br of entry e, as floats
  std::vector<float> x, y, c, s;      // position and cos/sin of the heading
  std::vector<float> th, dth, cb, sb; // heading, its increment, cos/sin of the slip angle
  std::vector<int32_t> real;          // -1 for the entries of states, 0 past them
  Tree(int m_, int n1_) : m(m_), n1(n1_),
                          size((m_ * n1_ + kLanes - 1) / kLanes * kLanes) {
    for (auto* v : {&stage, &branch, &x, &y, &c, &s, &th, &dth, &cb, &sb}) v->assign(size, 0.f);
    real.assign(size, 0);
    for (int e = 0; e < size; ++e) {
      stage[e] = float(std::min(e / m, n1 - 1));
      branch[e] = float(e % m);
      real[e] = e < m * n1 ? -1 : 0;
    }
  }
  int At(int br, int i) const { return i * m + br; }
};

// out[e + M] = out[e] + inc[e] for the states e of stages 0..N-1 (a prefix sum along each
// branch, in stage order), out[e] = 0 for stage 0. The running sums of kLanes branches at a
// time stay in registers (the last group overlaps the one before it where kLanes does not
// divide M: both compute the same sums).
inline void BranchSums(const std::vector<float>& inc, std::vector<float>& out, int m, int n1) {
  for (int e = 0; e < m; ++e) out[e] = 0.f;
  if (m < kLanes) {
    for (int e = 0; e < m * (n1 - 1); ++e) out[e + m] = out[e] + inc[e];
    return;
  }
  constexpr int kGroups = 4;   // running sums per pass
  int offsets[kGroups];
  for (int g0 = 0; g0 < m; g0 += kGroups * kLanes) {
    int count = 0;
    for (int o = g0; o < m && count < kGroups; o += kLanes)
      offsets[count++] = std::min(o, m - kLanes);
    V acc[kGroups] = {};
    for (int i = 0; i + 1 < n1; ++i)
      for (int g = 0; g < count; ++g) {
        acc[g] += Load(&inc[i * m + offsets[g]]);
        Store(&out[(i + 1) * m + offsets[g]], acc[g]);
      }
  }
}

// Builds the tree of one scene (tree.build_tree): delta, v the (sanitised) measured steering
// angle and speed, pose [x0, y0, theta0] (only for the finiteness of the world-frame states).
// Returns whether every state [x, y, theta, delta, v], mapped into the world frame as
// tree.to_world does, is finite. Each pass runs over all entries of the tree in vectors.
bool BuildTree(float delta, float v, const float* pose, const float* prm, Tree& t) {
  const float dmax = prm[kDeltaMax], rate_max = prm[kRateMax], t_s = prm[kTs];
  const float inv_lr = 1.f / prm[kLr], k = prm[kSlipRatio];
  const float d0 = Min(Max(Splat(delta), Splat(-dmax)), Splat(dmax))[0];
  const float v0 = Max(Splat(v), Splat(prm[kSpeedFloor]))[0];
  const float a_stop = -v0 / prm[kHorizon];
  const float x0 = pose[0], y0 = pose[1], th0 = pose[2];
  const float c0 = std::cos(th0), s0 = std::sin(th0);
  const int m = t.m;
  VI ok = VI{} == 0;
  // Steering angle and speed of every state, the slip angle's cos/sin and the heading's
  // increment: tree.steering_rates, _steering_profile, tree_speed, dynamics.slip_trig.
  for (int e = 0; e < t.size; e += kLanes) {
    const V ti = Load(&t.stage[e]) * t_s;
    const V rate = -rate_max + 2.f * rate_max * Load(&t.branch[e]) / float(m - 1);
    const V steer = Min(Max(d0 + ti * rate, Splat(-dmax)), Splat(dmax));
    const V speed = Max(v0 + ti * a_stop, V{});
    ok &= ~LoadI(&t.real[e]) | (Finite(steer) & Finite(speed));
    const V step = t_s * speed;
    V cd, sd;
    SinCos(steer, &sd, &cd);
    const V ks = k * sd;
    const V inv_norm = Rsqrt(cd * cd + ks * ks);
    const V cb = cd * inv_norm, sb = ks * inv_norm;
    Store(&t.cb[e], cb);
    Store(&t.sb[e], sb);
    Store(&t.dth[e], step * sb * inv_lr);
  }
  BranchSums(t.dth, t.th, m, t.n1);
  for (int e = 0; e < t.size; e += kLanes) {
    V ct, st;
    SinCos(Load(&t.th[e]), &st, &ct);
    Store(&t.c[e], ct);
    Store(&t.s[e], st);
  }
  // Positions: the increments step (cos(theta) cos(beta) - sin(theta) sin(beta), ...) summed
  // along each branch (here into dth and cb, no longer needed, then into x and y).
  for (int e = 0; e < t.size; e += kLanes) {
    const V ti = Load(&t.stage[e]) * t_s;
    const V step = t_s * Max(v0 + ti * a_stop, V{});
    const V ct = Load(&t.c[e]), st = Load(&t.s[e]), cb = Load(&t.cb[e]), sb = Load(&t.sb[e]);
    Store(&t.dth[e], step * (ct * cb - st * sb));
    Store(&t.cb[e], step * (st * cb + ct * sb));
  }
  BranchSums(t.dth, t.x, m, t.n1);
  BranchSums(t.cb, t.y, m, t.n1);
  for (int e = 0; e < t.size; e += kLanes) {
    const V x = Load(&t.x[e]), y = Load(&t.y[e]);
    ok &= ~LoadI(&t.real[e]) | (Finite(x0 + c0 * x - s0 * y) & Finite(y0 + s0 * x + c0 * y) &
                                Finite(th0 + Load(&t.th[e])));
  }
  bool all = true;
  for (int l = 0; l < kLanes; ++l) all &= ok[l] != 0;
  return all;
}

// A box in the tree's frame, with what collision._parallelograms computes once per box.
struct Box {
  float x, y, c, s, l_a, l_b, w_a, w_b;
  float cull2;   // squared distance beyond which no state can touch it
  bool exact;    // the exact test (else the 9-point test)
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

// The boxes of one scene in the tree's frame: stage-major, (S, count) for the `count` valid
// slots, S = 1 (the same boxes at every stage: static obstacles) or S = N1 (one rectangle per
// stage: moving obstacles, jax_acc/core/prediction.py), and for each block of kBlock stages and
// slot the bounding rectangle of the slot's centres over the block's stages and their largest
// culling radius (the same as the box's own for S = 1).
constexpr int kBlock = 16;
struct Boxes {
  int stages = 0, count = 0;
  int slot[kMaxBoxes];
  std::vector<Box> box;                                      // (S, count)
  std::vector<float> x_lo, x_hi, y_lo, y_hi, cull2;          // (blocks, count)
  const Box& At(int stage, int c) const { return box[(stages == 1 ? 0 : stage) * count + c]; }
};

// A box of centre (x, y), heading (c, s) = (cos, sin) of its yaw and size (length, width) in the
// tree's frame, for the ellipse of semi-axes 1 / inv_a, 1 / inv_b (outer: the larger).
inline Box MakeBox(float x, float y, float c, float s, float length, float width, bool exact,
                   float inv_a, float inv_b, float outer) {
  const float half_l = 0.5f * length, half_w = 0.5f * width;
  Box o;
  o.x = x; o.y = y; o.c = c; o.s = s;
  o.l_a = half_l * inv_a; o.l_b = half_l * inv_b;
  o.w_a = half_w * inv_a; o.w_b = half_w * inv_b;
  o.exact = exact;
  // Every point of a colliding box lies within the ellipse, so within max(a, b) of the state:
  // the box's centre lies within max(a, b) + its half diagonal. Culling keeps a margin of 1e-3
  // relative (float32 rounds these distances at 1e-7), so it never drops a collision.
  const float reach = (outer + std::sqrt(half_l * half_l + half_w * half_w)) * 1.001f + 1e-6f;
  o.cull2 = std::isfinite(reach) ? reach * reach : INFINITY;
  return o;
}

// The valid slots of bx (from valid (K,)) and room for S stages of boxes.
void StartBoxes(int stages, int k, const int32_t* valid, Boxes& bx) {
  bx.stages = stages;
  bx.count = 0;
  for (int j = 0; j < k; ++j)
    if (valid[j]) bx.slot[bx.count++] = j;
  bx.box.resize(size_t(stages) * bx.count);
}

// The bounding rectangles of each slot's centres over each block of stages, and their largest
// culling radius (Boxes).
void BlockBounds(int n1, Boxes& bx) {
  const int count = bx.count, stages = bx.stages;
  const int blocks = (n1 + kBlock - 1) / kBlock;
  for (auto* v : {&bx.x_lo, &bx.y_lo}) v->assign(size_t(blocks) * count, INFINITY);
  for (auto* v : {&bx.x_hi, &bx.y_hi}) v->assign(size_t(blocks) * count, -INFINITY);
  bx.cull2.assign(size_t(blocks) * count, -INFINITY);
  for (int blk = 0; blk < blocks; ++blk)
    for (int c = 0; c < count; ++c) {
      const size_t o = size_t(blk) * count + c;
      const int i_end = stages == 1 ? 1 : std::min(n1, (blk + 1) * kBlock);
      for (int i = stages == 1 ? 0 : blk * kBlock; i < i_end; ++i) {
        const Box& q = bx.At(i, c);
        bx.x_lo[o] = q.x < bx.x_lo[o] ? q.x : bx.x_lo[o];
        bx.x_hi[o] = q.x > bx.x_hi[o] ? q.x : bx.x_hi[o];
        bx.y_lo[o] = q.y < bx.y_lo[o] ? q.y : bx.y_lo[o];
        bx.y_hi[o] = q.y > bx.y_hi[o] ? q.y : bx.y_hi[o];
        bx.cull2[o] = q.cull2 > bx.cull2[o] ? q.cull2 : bx.cull2[o];
      }
    }
}

// Fills bx from given boxes (S, K, 5), valid (K,) and exact_box (K,) (a slot tested exactly
// whatever `exact` says) for a tree of n1 stages.
void PrepareBoxes(int stages, int n1, int k, const float* boxes, const int32_t* valid,
                  const int32_t* exact_box, float a, float b, bool exact, Boxes& bx) {
  const float inv_a = 1.f / a, inv_b = 1.f / b, outer = std::max(a, b);
  StartBoxes(stages, k, valid, bx);
  for (int st = 0; st < stages; ++st)
    for (int c = 0; c < bx.count; ++c) {
      const int j = bx.slot[c];
      const float* q = boxes + kBoxFields * (size_t(st) * k + j);
      bx.box[size_t(st) * bx.count + c] = MakeBox(q[0], q[1], std::cos(q[2]), std::sin(q[2]), q[3],
                                                  q[4], exact || exact_box[j] != 0, inv_a, inv_b,
                                                  outer);
    }
  BlockBounds(n1, bx);
}

// Below this yaw rate [rad/s] the arc is a straight line (prediction.py's _SMALL_RATE).
constexpr float kSmallRate = 1e-4f;

// prediction.swept_boxes in the tree's frame, for one box q [x, y, yaw, length, width] moving
// at (vx, vy) [m/s] and turning at w [rad/s], over the windows [t_lo[i], t_hi[i]] of stages
// i0 .. i0 + kLanes - 1: writes the rectangles' centres, the cos and sin of their yaw (by the
// angle sums from cos0, sin0 of the box's yaw), lengths and widths, one stage per lane.
inline void SweepLanes(const float* q, float cos0, float sin0, float vx, float vy, float w,
                       V t_lo, V t_hi, V* x, V* y, V* c, V* s, V* length, V* width) {
  const V t_mid = 0.5f * (t_lo + t_hi);
  const V angle = w * t_mid;
  V sa, ca;
  SinCos(angle, &sa, &ca);
  V c_int, s_int;
  if (std::fabs(w) < kSmallRate) {   // int_0^t cos(w s) ds and int_0^t sin(w s) ds: the series
    c_int = t_mid - w * w * t_mid * t_mid * t_mid / 6.f;
    s_int = w * t_mid * t_mid / 2.f;
  } else {
    c_int = sa / w;
    s_int = (1.f - ca) / w;
  }
  *x = q[0] + (vx * c_int - vy * s_int);
  *y = q[1] + (vy * c_int + vx * s_int);
  *c = cos0 * ca - sin0 * sa;
  *s = sin0 * ca + cos0 * sa;
  const V span = t_hi - t_lo;
  const float speed = std::hypot(vx, vy), aw = std::fabs(w);
  const float v_l = cos0 * vx + sin0 * vy, v_w = -sin0 * vx + cos0 * vy;
  const float half_l = 0.5f * q[3], half_w = 0.5f * q[4];
  const V sagitta = speed * aw * span * span / 8.f;
  const V grow_l = half_w * aw * span / 2.f + std::fabs(v_l) * span / 2.f + sagitta;
  const V grow_w = half_l * aw * span / 2.f + std::fabs(v_w) * span / 2.f + sagitta;
  *length = q[3] + 2.f * grow_l;
  *width = q[4] + 2.f * grow_w;
}

// Fills bx with one rectangle per stage and valid slot (prediction.swept_boxes): boxes (K, 5)
// and motion (K, 3) [vx, vy, yaw rate] in the tree's frame, windows (2, N1) [t_lo; t_hi].
// Slots that do not move keep their box at every stage (the same values as PrepareBoxes).
void SweepBoxes(int n1, int k, const float* boxes, const float* motion, const float* windows,
                const int32_t* valid, const int32_t* exact_box, float a, float b, bool exact,
                Boxes& bx) {
  const float inv_a = 1.f / a, inv_b = 1.f / b, outer = std::max(a, b);
  StartBoxes(n1, k, valid, bx);
  const int count = bx.count;
  for (int c = 0; c < count; ++c) {
    const int j = bx.slot[c];
    const float* q = boxes + kBoxFields * j;
    const float vx = motion[3 * j], vy = motion[3 * j + 1], w = motion[3 * j + 2];
    const float cos0 = std::cos(q[2]), sin0 = std::sin(q[2]);
    const bool ex = exact || exact_box[j] != 0;
    for (int i0 = 0; i0 < n1; i0 += kLanes) {
      V t_lo, t_hi;
      for (int l = 0; l < kLanes; ++l) {
        const int i = std::min(i0 + l, n1 - 1);
        t_lo[l] = windows[i];
        t_hi[l] = windows[n1 + i];
      }
      V x, y, cs, sn, length, width;
      SweepLanes(q, cos0, sin0, vx, vy, w, t_lo, t_hi, &x, &y, &cs, &sn, &length, &width);
      for (int l = 0; l < kLanes && i0 + l < n1; ++l)
        bx.box[size_t(i0 + l) * count + c] =
            MakeBox(x[l], y[l], cs[l], sn[l], length[l], width[l], ex, inv_a, inv_b, outer);
    }
  }
  BlockBounds(n1, bx);
}

// The first colliding stage of each branch of tree t (N1 where none) against the boxes bx, with
// the ego ellipse's semi-axes a, b; writes first (M,).
void FirstCollision(const Tree& t, const Boxes& bx, float a, float b, int32_t* first) {
  const float inv_a = 1.f / a, inv_b = 1.f / b;
  const int count = bx.count;
  // Stages in blocks of kBlock: a box whose centres over the block cannot come within reach of
  // the block's bounding rectangle is not tested at its states. The distance of the two
  // rectangles is at most any state's distance to the box's centre at that state's stage, in
  // float32 too (rounding is monotonic), so no state the per-state test keeps is skipped. NaN
  // states stay out of the rectangle (they never collide).
  int candidates[kMaxBoxes];
  for (int br = 0; br < t.m; ++br) {
    int hit = t.n1;
    for (int i0 = 0, blk = 0; i0 < t.n1 && hit == t.n1; i0 += kBlock, ++blk) {
      const int i1 = std::min(t.n1, i0 + kBlock);
      float x_lo = INFINITY, x_hi = -INFINITY, y_lo = INFINITY, y_hi = -INFINITY;
      for (int i = i0; i < i1; ++i) {
        const float sx = t.x[t.At(br, i)], sy = t.y[t.At(br, i)];
        x_lo = sx < x_lo ? sx : x_lo; x_hi = sx > x_hi ? sx : x_hi;
        y_lo = sy < y_lo ? sy : y_lo; y_hi = sy > y_hi ? sy : y_hi;
      }
      int near = 0;
      for (int c = 0; c < count; ++c) {
        const size_t o = size_t(blk) * count + c;
        const float dx = std::max(std::max(x_lo - bx.x_hi[o], bx.x_lo[o] - x_hi), 0.f);
        const float dy = std::max(std::max(y_lo - bx.y_hi[o], bx.y_lo[o] - y_hi), 0.f);
        if (dx * dx + dy * dy <= bx.cull2[o]) candidates[near++] = c;
      }
      if (near == 0) continue;
      for (int i = i0; i < i1 && hit == t.n1; ++i) {
        const int e = t.At(br, i);
        const float sx = t.x[e], sy = t.y[e], ct = t.c[e], st = t.s[e];
        for (int c = 0; c < near; ++c) {
          const Box& bj = bx.At(i, candidates[c]);
          const float dx = bj.x - sx, dy = bj.y - sy;
          if (!(dx * dx + dy * dy <= bj.cull2)) continue;  // far (NaN: no collision, as in JAX)
          if (Collides(sx, sy, ct, st, bj, inv_a, inv_b, bj.exact)) {
            hit = i;
            break;
          }
        }
      }
    }
    first[br] = hit;
  }
}

// Every state's collision (the full matrix, collision.collision_matrix): hits (M, N1) row-major,
// each state of tree t against the boxes bx, with the same culling as FirstCollision but no
// early stop; first (M,) the first colliding stage of each branch (N1 where none), as
// FirstCollision finds it.
void AllCollisions(const Tree& t, const Boxes& bx, float a, float b, bool* hits, int32_t* first) {
  const float inv_a = 1.f / a, inv_b = 1.f / b;
  const int count = bx.count;
  int candidates[kMaxBoxes];
  for (int br = 0; br < t.m; ++br) {
    int hit = t.n1;
    bool* row = hits + size_t(br) * t.n1;
    for (int i0 = 0, blk = 0; i0 < t.n1; i0 += kBlock, ++blk) {
      const int i1 = std::min(t.n1, i0 + kBlock);
      float x_lo = INFINITY, x_hi = -INFINITY, y_lo = INFINITY, y_hi = -INFINITY;
      for (int i = i0; i < i1; ++i) {
        const float sx = t.x[t.At(br, i)], sy = t.y[t.At(br, i)];
        x_lo = sx < x_lo ? sx : x_lo; x_hi = sx > x_hi ? sx : x_hi;
        y_lo = sy < y_lo ? sy : y_lo; y_hi = sy > y_hi ? sy : y_hi;
      }
      int near = 0;
      for (int c = 0; c < count; ++c) {
        const size_t o = size_t(blk) * count + c;
        const float dx = std::max(std::max(x_lo - bx.x_hi[o], bx.x_lo[o] - x_hi), 0.f);
        const float dy = std::max(std::max(y_lo - bx.y_hi[o], bx.y_lo[o] - y_hi), 0.f);
        if (dx * dx + dy * dy <= bx.cull2[o]) candidates[near++] = c;
      }
      for (int i = i0; i < i1; ++i) {
        const int e = t.At(br, i);
        const float sx = t.x[e], sy = t.y[e], ct = t.c[e], st = t.s[e];
        bool h = false;
        for (int c = 0; c < near && !h; ++c) {
          const Box& bj = bx.At(i, candidates[c]);
          const float dx = bj.x - sx, dy = bj.y - sy;
          if (!(dx * dx + dy * dy <= bj.cull2)) continue;
          h = Collides(sx, sy, ct, st, bj, inv_a, inv_b, bj.exact);
        }
        row[i] = h;
        if (h && hit == t.n1) hit = i;
      }
    }
    first[br] = hit;
  }
}

// A non-finite value as 0 (jnp.nan_to_num(x, nan=0, posinf=0, neginf=0)).
inline float Clean(float x) { return std::isfinite(x) ? x : 0.f; }

// Writes tree t's states (M, N1, 5) [x, y, theta, delta, v], as tree.build_tree returns them
// (the steering angle and speed of each state recomputed as BuildTree computes them, from the
// same measured delta and v and parameters): in the vehicle frame, or (world) mapped into the
// world frame of pose [x0, y0, theta0] as tree.to_world does, non-finite values as 0 (what
// compute_command returns as FilterOutput.tree).
void WriteStates(float delta, float v, const float* pose, const float* prm, bool world, Tree& t,
                 float* out) {
  const float dmax = prm[kDeltaMax], rate_max = prm[kRateMax], t_s = prm[kTs];
  const float d0 = Min(Max(Splat(delta), Splat(-dmax)), Splat(dmax))[0];
  const float v0 = Max(Splat(v), Splat(prm[kSpeedFloor]))[0];
  const float a_stop = -v0 / prm[kHorizon];
  const int m = t.m;
  for (int e = 0; e < t.size; e += kLanes) {   // into dth and cb (scratch after BuildTree)
    const V ti = Load(&t.stage[e]) * t_s;
    const V rate = -rate_max + 2.f * rate_max * Load(&t.branch[e]) / float(m - 1);
    Store(&t.dth[e], Min(Max(d0 + ti * rate, Splat(-dmax)), Splat(dmax)));
    Store(&t.cb[e], Max(v0 + ti * a_stop, V{}));
  }
  if (!world) {
    for (int br = 0; br < m; ++br)
      for (int i = 0; i < t.n1; ++i) {
        const int e = t.At(br, i);
        float* o = out + (size_t(br) * t.n1 + i) * 5;
        o[0] = t.x[e]; o[1] = t.y[e]; o[2] = t.th[e]; o[3] = t.dth[e]; o[4] = t.cb[e];
      }
    return;
  }
  const float x0 = pose[0], y0 = pose[1], th0 = pose[2];
  const float c0 = std::cos(th0), s0 = std::sin(th0);
  for (int br = 0; br < m; ++br)
    for (int i = 0; i < t.n1; ++i) {
      const int e = t.At(br, i);
      const float x = t.x[e], y = t.y[e];
      float* o = out + (size_t(br) * t.n1 + i) * 5;
      o[0] = Clean(x0 + c0 * x - s0 * y);
      o[1] = Clean(y0 + s0 * x + c0 * y);
      o[2] = Clean(th0 + t.th[e]);
      o[3] = Clean(t.dth[e]);
      o[4] = Clean(t.cb[e]);
    }
}

// How the boxes are given (the FFI attribute `boxes_mode`).
enum BoxesMode { kStatic = 0, kSwept = 1, kPerStage = 2 };

// Scenes [begin, end): delta, v (B,), pose (B, 3), boxes (B, K, 5) (kPerStage: (B, N1, K, 5)),
// valid and exact_box (B, K), motion (B, K, 3), windows (B, 2, N1), prm (B, 9); writes first
// (B, M) and finite (B,). kStatic: every stage against the boxes; kSwept: each stage against
// the boxes swept over its window (SweepBoxes); kPerStage: each stage against its own boxes.
void SolveRange(int64_t begin, int64_t end, int m, int n1, int k, const float* delta,
                const float* v, const float* pose, const float* boxes, const int32_t* valid,
                const int32_t* exact_box, const float* motion, const float* windows,
                const float* prm, bool exact, int mode, int32_t* first, int32_t* finite,
                float* states = nullptr, bool* hits = nullptr, bool world = false) {
  Tree t(m, n1);
  Boxes bx;
  const int64_t stride = int64_t(mode == kPerStage ? n1 : 1) * k * kBoxFields;
  for (int64_t s = begin; s < end; ++s) {
    const float* p = prm + s * kParams;
    finite[s] = BuildTree(delta[s], v[s], pose + s * kPoseFields, p, t);
    if (mode == kSwept)
      SweepBoxes(n1, k, boxes + s * stride, motion + s * k * 3, windows + s * 2 * n1,
                 valid + s * k, exact_box + s * k, p[kA], p[kB], exact, bx);
    else
      PrepareBoxes(mode == kPerStage ? n1 : 1, n1, k, boxes + s * stride, valid + s * k,
                   exact_box + s * k, p[kA], p[kB], exact, bx);
    if (hits == nullptr) {
      FirstCollision(t, bx, p[kA], p[kB], first + s * m);
    } else {
      AllCollisions(t, bx, p[kA], p[kB], hits + s * m * n1, first + s * m);
      WriteStates(delta[s], v[s], pose + s * kPoseFields, p, world, t, states + s * m * n1 * 5);
    }
  }
}

}  // namespace

extern "C" {

// Plain C entry (ctypes), the FFI handler's computation on one thread: delta, v (B,), pose
// (B, 3), boxes (B, K, 5) (mode 2: (B, N1, K, 5)), valid and exact_box (B, K), motion (B, K, 3),
// windows (B, 2, N1), prm (B, 9); writes first (B, M), finite (B,).
void jax_acc_tree_first_collision_batch(int64_t batch, int m, int n_steps, int k,
                                        const float* delta, const float* v, const float* pose,
                                        const float* boxes, const int32_t* valid,
                                        const int32_t* exact_box, const float* motion,
                                        const float* windows, const float* prm, int exact,
                                        int mode, int32_t* first, int32_t* finite) {
  if (k > kMaxBoxes || m < 2 || n_steps < 1 || mode < 0 || mode > 2) return;
  SolveRange(0, batch, m, n_steps + 1, k, delta, v, pose, boxes, valid, exact_box, motion,
             windows, prm, exact != 0, mode, first, finite);
}

// The same, also writing the tree states (B, M, N1, 5) [x, y, theta, delta, v] (world: in the
// world frame, non-finite values as 0; else in the vehicle frame) and every state's collision
// hits (B, M, N1) (the FFI handler JaxAccTreeFull).
void jax_acc_tree_full_batch(int64_t batch, int m, int n_steps, int k, const float* delta,
                             const float* v, const float* pose, const float* boxes,
                             const int32_t* valid, const int32_t* exact_box, const float* motion,
                             const float* windows, const float* prm, int exact, int mode,
                             int32_t* first, int32_t* finite, float* states, bool* hits,
                             int world) {
  if (k > kMaxBoxes || m < 2 || n_steps < 1 || mode < 0 || mode > 2) return;
  SolveRange(0, batch, m, n_steps + 1, k, delta, v, pose, boxes, valid, exact_box, motion,
             windows, prm, exact != 0, mode, first, finite, states, hits, world != 0);
}

// The swept rectangles alone (tests): boxes (B, K, 5), motion (B, K, 3), windows (B, 2, N1);
// writes (B, N1, K, 6) [x, y, cos(yaw), sin(yaw), length, width] (all slots valid).
void jax_acc_swept_boxes_batch(int64_t batch, int n1, int k, const float* boxes,
                               const float* motion, const float* windows, float* out) {
  if (k > kMaxBoxes) return;
  std::vector<int32_t> valid(k, 1), exact_box(k, 0);
  Boxes bx;
  for (int64_t b = 0; b < batch; ++b) {
    SweepBoxes(n1, k, boxes + b * k * kBoxFields, motion + b * k * 3, windows + b * 2 * n1,
               valid.data(), exact_box.data(), 1.f, 1.f, false, bx);
    for (int i = 0; i < n1; ++i)
      for (int j = 0; j < k; ++j) {
        const Box& q = bx.At(i, j);
        float* o = out + ((b * n1 + i) * k + j) * 6;
        o[0] = q.x; o[1] = q.y; o[2] = q.c; o[3] = q.s; o[4] = 2.f * q.l_a; o[5] = 2.f * q.w_a;
      }
  }
}

// The tree alone (tests): writes x, y, cos and sin of the heading, (B, M, N+1) each, and
// finite (B,).
void jax_acc_tree_batch(int64_t batch, int m, int n_steps, const float* delta, const float* v,
                        const float* pose, const float* prm, float* x, float* y, float* c,
                        float* s, int32_t* finite) {
  if (m < 2 || n_steps < 1) return;
  const int n1 = n_steps + 1;
  Tree t(m, n1);
  for (int64_t b = 0; b < batch; ++b) {
    finite[b] = BuildTree(delta[b], v[b], pose + b * kPoseFields, prm + b * kParams, t);
    for (int br = 0; br < m; ++br)
      for (int i = 0; i < n1; ++i) {
        const int64_t o = (b * m + br) * n1 + i;
        const int e = t.At(br, i);
        x[o] = t.x[e]; y[o] = t.y[e]; c[o] = t.c[e]; s[o] = t.s[e];
      }
  }
}

// The collision search alone (tests), on given tree states: x, y (B, M, N1), heading
// (B, M, N1, 2) [cos, sin], boxes (B, S, K, 5), valid and exact_box (B, K), axes (B, 2);
// writes first (B, M).
void jax_acc_first_collision_batch(int64_t batch, int m, int n1, int stages, int k,
                                   const float* x, const float* y, const float* heading,
                                   const float* boxes, const int32_t* valid,
                                   const int32_t* exact_box, const float* axes, int exact,
                                   int32_t* first) {
  if (k > kMaxBoxes || (stages != 1 && stages != n1)) return;
  Tree t(m, n1);
  Boxes bx;
  for (int64_t b = 0; b < batch; ++b) {
    for (int br = 0; br < m; ++br)
      for (int i = 0; i < n1; ++i) {
        const int64_t o = (b * m + br) * n1 + i;
        const int e = t.At(br, i);
        t.x[e] = x[o]; t.y[e] = y[o]; t.c[e] = heading[2 * o]; t.s[e] = heading[2 * o + 1];
      }
    PrepareBoxes(stages, n1, k, boxes + b * stages * k * kBoxFields, valid + b * k,
                 exact_box + b * k, axes[2 * b], axes[2 * b + 1], exact != 0, bx);
    FirstCollision(t, bx, axes[2 * b], axes[2 * b + 1], first + b * m);
  }
}

}  // extern "C"

namespace ffi = xla::ffi;

// XLA FFI handler. Operands, with any number of leading batch dimensions: delta (...), v (...),
// pose (..., 3), boxes (..., K, 5) in the scene's vehicle frame (boxes_mode 2: (..., N+1, K, 5),
// one set per stage), valid and exact_box (..., K) int32, motion (..., K, 3) [vx, vy, yaw rate]
// in the vehicle frame, windows (..., 2, N+1) [t_lo; t_hi] (prediction.stage_windows), prm
// (..., 9) (first_collision.py's PARAM_FIELDS). Results: first (..., M) int32, finite (...)
// int32. Attributes: exact (0: the point test, but for the slots exact_box sets), n_steps,
// boxes_mode (BoxesMode: 0 the boxes at every stage, motion and windows unread; 1 each stage
// against the boxes swept over its window; 2 each stage against its own boxes). The batch is
// split over XLA's intra-op thread pool.
// The operands' shapes (both handlers): an error message, or nullptr where they match.
static const char* CheckOperands(const ffi::Buffer<ffi::F32>& delta,
                                 const ffi::Buffer<ffi::F32>& v, const ffi::Buffer<ffi::F32>& pose,
                                 const ffi::Buffer<ffi::F32>& boxes,
                                 const ffi::Buffer<ffi::S32>& valid,
                                 const ffi::Buffer<ffi::S32>& exact_box,
                                 const ffi::Buffer<ffi::F32>& motion,
                                 const ffi::Buffer<ffi::F32>& windows,
                                 const ffi::Buffer<ffi::F32>& prm, int64_t first_count,
                                 int64_t finite_count, int m, int32_t n_steps, int32_t boxes_mode,
                                 int* k_out) {
  const auto bd = boxes.dimensions();
  if (bd.size() < 2 || bd.back() != kBoxFields)
    return "jax_acc tree first collision: bad operand ranks";
  const int k = int(bd[bd.size() - 2]);
  *k_out = k;
  if (k > kMaxBoxes) return "jax_acc tree first collision: more than 64 obstacle slots";
  if (m < 2 || n_steps < 1) return "jax_acc tree first collision: M >= 2, N >= 1 needed";
  if (boxes_mode < 0 || boxes_mode > 2)
    return "jax_acc tree first collision: boxes_mode 0, 1 or 2";
  const int64_t batch = int64_t(delta.element_count()), n1 = n_steps + 1;
  const int64_t per_scene = (boxes_mode == kPerStage ? n1 : 1) * k * kBoxFields;
  if (int64_t(v.element_count()) != batch || int64_t(pose.element_count()) != kPoseFields * batch ||
      int64_t(boxes.element_count()) != batch * per_scene ||
      int64_t(valid.element_count()) != batch * k ||
      int64_t(exact_box.element_count()) != batch * k ||
      int64_t(motion.element_count()) != batch * k * 3 ||
      int64_t(windows.element_count()) != batch * 2 * n1 ||
      int64_t(prm.element_count()) != kParams * batch || first_count != batch * m ||
      finite_count != batch)
    return "jax_acc tree first collision: operand sizes do not match";
  return nullptr;
}

static ffi::Error TreeFirstCollisionImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> delta,
                                         ffi::Buffer<ffi::F32> v, ffi::Buffer<ffi::F32> pose,
                                         ffi::Buffer<ffi::F32> boxes,
                                         ffi::Buffer<ffi::S32> valid,
                                         ffi::Buffer<ffi::S32> exact_box,
                                         ffi::Buffer<ffi::F32> motion,
                                         ffi::Buffer<ffi::F32> windows,
                                         ffi::Buffer<ffi::F32> prm,
                                         ffi::ResultBuffer<ffi::S32> first,
                                         ffi::ResultBuffer<ffi::S32> finite, int32_t exact,
                                         int32_t n_steps, int32_t boxes_mode) {
  const auto fd = first->dimensions();
  if (fd.size() < 1)
    return ffi::Error::InvalidArgument("jax_acc tree first collision: bad operand ranks");
  const int m = int(fd.back());
  int k = 0;
  if (const char* err = CheckOperands(delta, v, pose, boxes, valid, exact_box, motion, windows,
                                      prm, int64_t(first->element_count()),
                                      int64_t(finite->element_count()), m, n_steps, boxes_mode,
                                      &k))
    return ffi::Error::InvalidArgument(err);
  const int64_t batch = int64_t(delta.element_count()), n1 = n_steps + 1;
  jax_acc::ParallelFor(pool, batch, [&](int64_t s0, int64_t s1) {
    SolveRange(s0, s1, m, int(n1), k, delta.typed_data(), v.typed_data(), pose.typed_data(),
               boxes.typed_data(), valid.typed_data(), exact_box.typed_data(),
               motion.typed_data(), windows.typed_data(), prm.typed_data(), exact != 0,
               boxes_mode, first->typed_data(), finite->typed_data());
  });
  return ffi::Error::Success();
}

// The same operands and attributes; results first and finite as JaxAccTreeFirstCollision's, and
// the tree states (..., M, N+1, 5) [x, y, theta, delta, v] (tree.build_tree; attribute world
// 1: mapped into the world frame by tree.to_world, non-finite values as 0) and every state's
// collision (..., M, N+1) (collision.collision_matrix): every state tested, no early stop.
static ffi::Error TreeFullImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> delta,
                               ffi::Buffer<ffi::F32> v, ffi::Buffer<ffi::F32> pose,
                               ffi::Buffer<ffi::F32> boxes, ffi::Buffer<ffi::S32> valid,
                               ffi::Buffer<ffi::S32> exact_box, ffi::Buffer<ffi::F32> motion,
                               ffi::Buffer<ffi::F32> windows, ffi::Buffer<ffi::F32> prm,
                               ffi::ResultBuffer<ffi::S32> first,
                               ffi::ResultBuffer<ffi::S32> finite,
                               ffi::ResultBuffer<ffi::F32> states,
                               ffi::ResultBuffer<ffi::PRED> hits, int32_t exact, int32_t n_steps,
                               int32_t boxes_mode, int32_t world) {
  const auto fd = first->dimensions();
  if (fd.size() < 1)
    return ffi::Error::InvalidArgument("jax_acc tree first collision: bad operand ranks");
  const int m = int(fd.back());
  int k = 0;
  if (const char* err = CheckOperands(delta, v, pose, boxes, valid, exact_box, motion, windows,
                                      prm, int64_t(first->element_count()),
                                      int64_t(finite->element_count()), m, n_steps, boxes_mode,
                                      &k))
    return ffi::Error::InvalidArgument(err);
  const int64_t batch = int64_t(delta.element_count()), n1 = n_steps + 1;
  if (int64_t(states->element_count()) != batch * m * n1 * 5 ||
      int64_t(hits->element_count()) != batch * m * n1)
    return ffi::Error::InvalidArgument("jax_acc tree first collision: result sizes do not match");
  jax_acc::ParallelFor(pool, batch, [&](int64_t s0, int64_t s1) {
    SolveRange(s0, s1, m, int(n1), k, delta.typed_data(), v.typed_data(), pose.typed_data(),
               boxes.typed_data(), valid.typed_data(), exact_box.typed_data(),
               motion.typed_data(), windows.typed_data(), prm.typed_data(), exact != 0,
               boxes_mode, first->typed_data(), finite->typed_data(), states->typed_data(),
               hits->typed_data(), world != 0);
  });
  return ffi::Error::Success();
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxAccTreeFull, TreeFullImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()   // delta
                                  .Arg<ffi::Buffer<ffi::F32>>()   // v
                                  .Arg<ffi::Buffer<ffi::F32>>()   // pose
                                  .Arg<ffi::Buffer<ffi::F32>>()   // boxes
                                  .Arg<ffi::Buffer<ffi::S32>>()   // valid
                                  .Arg<ffi::Buffer<ffi::S32>>()   // exact_box
                                  .Arg<ffi::Buffer<ffi::F32>>()   // motion
                                  .Arg<ffi::Buffer<ffi::F32>>()   // windows
                                  .Arg<ffi::Buffer<ffi::F32>>()   // prm
                                  .Ret<ffi::Buffer<ffi::S32>>()   // first
                                  .Ret<ffi::Buffer<ffi::S32>>()   // finite
                                  .Ret<ffi::Buffer<ffi::F32>>()   // states
                                  .Ret<ffi::Buffer<ffi::PRED>>()  // hits
                                  .Attr<int32_t>("exact")
                                  .Attr<int32_t>("n_steps")
                                  .Attr<int32_t>("boxes_mode")
                                  .Attr<int32_t>("world"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxAccTreeFirstCollision, TreeFirstCollisionImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()   // delta
                                  .Arg<ffi::Buffer<ffi::F32>>()   // v
                                  .Arg<ffi::Buffer<ffi::F32>>()   // pose
                                  .Arg<ffi::Buffer<ffi::F32>>()   // boxes
                                  .Arg<ffi::Buffer<ffi::S32>>()   // valid
                                  .Arg<ffi::Buffer<ffi::S32>>()   // exact_box
                                  .Arg<ffi::Buffer<ffi::F32>>()   // motion
                                  .Arg<ffi::Buffer<ffi::F32>>()   // windows
                                  .Arg<ffi::Buffer<ffi::F32>>()   // prm
                                  .Ret<ffi::Buffer<ffi::S32>>()   // first
                                  .Ret<ffi::Buffer<ffi::S32>>()   // finite
                                  .Attr<int32_t>("exact")
                                  .Attr<int32_t>("n_steps")
                                  .Attr<int32_t>("boxes_mode"));
