// The velocity QP's interior point (jax_acc/core/velocity_qp.py) as one fused CPU kernel.
//
// The same algorithm as velocity_qp._iterate, step for step and in float32: the starting point
// of _initial_iterate, Mehrotra predictor and corrector on one Riccati factorisation, the
// step-to-boundary rule, the stop test, and an iterate kept when its step would be non-finite.
// Scenes stream through the 8 lanes of a SIMD register (GCC/Clang vector extensions), the lanes'
// 11 x N rows staying in the core's caches, stored stage-major (a stage's 11 rows adjacent, so
// the per-stage passes read a few sequential streams, not one per row): a scene that stops (converged, a non-finite step, or
// its iteration budget spent) leaves its lane, and the next scene of the batch starts in it at
// once. The JAX version keeps iterating on the frozen iterates, so the result is the same
// iterate. Round-off differs (summation order).
//
// Entry points: JaxAccQpSolve, an XLA FFI handler (registered by jax_acc/kernels/qp.py), and
// jax_acc_qp_solve_batch, plain C.

#include <algorithm>
#include <atomic>
#include <memory>
#include <cmath>
#include <condition_variable>
#include <cstdint>
#include <mutex>
#include <vector>

#include "xla/ffi/api/ffi.h"
#include "parallel_for.h"

namespace {


constexpr int kRows = 11;
constexpr float kStepToBoundary = 0.99f;
constexpr float kMuStop = 1e-6f;
constexpr float kResidualStop = 1e-5f;
constexpr float kMuRel = 1e-6f;
constexpr float kSignSoft[4] = {1.f, -1.f, 1.f, -1.f};  // d c / d (a, a, j, j)
constexpr float kSignHard[3] = {1.f, 1.f, -1.f};        // d c / d (s, v, v)
constexpr int kParams = 9;

// Scenes run in groups of kLanes, one per SIMD lane (GCC/Clang vector extensions: every
// arithmetic operator acts lane by lane, a comparison gives a lane mask). Lanes<8> solves
// whole groups of 8, Lanes<1> the rest of a batch (a lane's arithmetic does not depend on
// the width: the kernel is built with -ffp-contract=off, so no fused multiply-add differs).
template <int kLanes> struct Vectors;
template <> struct Vectors<8> {
  typedef float V __attribute__((vector_size(32)));
  typedef int32_t VI __attribute__((vector_size(32)));
};
template <> struct Vectors<1> {
  typedef float V __attribute__((vector_size(4)));
  typedef int32_t VI __attribute__((vector_size(4)));
};

template <int kLanes>
struct Lanes {
  typedef typename Vectors<kLanes>::V V;
  typedef typename Vectors<kLanes>::VI VI;

  static V Splat(float x) { return V{} + x; }
  // Stage-major rows: row q of stage i of the 11-row arrays (sigma, y, rp, ...) and of the
  // 4-row arrays of the soft rows (t, inv_h, ...), so that a stage's rows are adjacent.
  static int R(int q, int i) { return i * kRows + q; }
  static int S(int q, int i) { return i * 4 + q; }
  // NaN-propagating, as jnp.maximum / jnp.minimum / jnp.max.
  static V Max(V a, V b) { return a != a ? a : (a > b ? a : b); }
  static V Min(V a, V b) { return a != a ? a : (a < b ? a : b); }
  static V Abs(V a) { return a < V{} ? -a : a; }
  static VI Finite(V x) { V z = x - x; return z == z; }   // inf - inf and NaN are NaN

  // Parameters of the lanes' scenes (jax_acc/kernels/qp.py's PARAM_FIELDS order).
  struct Params {
    V t_s, v_min, a_min, a_max, j_max, w_vdes, w_vterm, c1, c2;
    V t, t2, t3;   // t_s, t_s^2/2, t_s^3/6
  };

  struct Scene {
    V v0, a0, v_des, s_safe;
    const V* v_upper;  // N
  };

  // Workspace of one group: every array of one iterate and one iteration.
  struct Work {
    int n;
    std::vector<V> buf;
    V *jerk, *t, *sigma, *y;                    // iterate: N, 4N, 11N, 11N
    V *s, *v, *a;                               // N+1 each
    V *rp, *inv_sigma, *d, *inv_y, *w;          // 11N each
    V *inv_h, *keep, *rhs_t;                    // 4N each
    V *qs, *qv, *qa, *r, *track_g;              // N+1, N+1, N+1, N, N+1
    V *h0, *h1, *h2, *inv_g, *k;                // N each (factor, gain)
    V *gs, *gv, *ga, *rl;                       // N+1, N+1, N+1, N
    V *dj, *ds, *dv, *da;                       // N, N+1, N+1, N+1
    V *dt, *dsig, *dy, *corr;                   // 4N, 11N each
    V *n_jerk, *n_t, *n_sigma, *n_y;            // candidate iterate
    V *v_upper;                                 // N

    explicit Work(int n_steps) : n(n_steps) {
      const size_t n1 = n + 1, m = size_t(kRows) * n;
      std::vector<size_t> sizes = {size_t(n), 4 * size_t(n), m, m, n1, n1, n1, m, m, m, m, m,
                                   4 * size_t(n), 4 * size_t(n), 4 * size_t(n), n1, n1, n1,
                                   size_t(n), n1, size_t(n), size_t(n), size_t(n), size_t(n),
                                   size_t(n), n1, n1, n1, size_t(n), size_t(n), n1, n1, n1,
                                   4 * size_t(n), m, m, m, size_t(n), 4 * size_t(n), m, m,
                                   size_t(n)};
      size_t total = 0;
      for (size_t z : sizes) total += z;
      buf.assign(total, V{});
      V* p = buf.data();
      size_t next = 0;
      auto take = [&]() { V* q = p; p += sizes[next++]; return q; };
      jerk = take(); t = take(); sigma = take(); y = take();
      s = take(); v = take(); a = take();
      rp = take(); inv_sigma = take(); d = take(); inv_y = take(); w = take();
      inv_h = take(); keep = take(); rhs_t = take();
      qs = take(); qv = take(); qa = take(); r = take(); track_g = take();
      h0 = take(); h1 = take(); h2 = take(); inv_g = take(); k = take();
      gs = take(); gv = take(); ga = take(); rl = take();
      dj = take(); ds = take(); dv = take(); da = take();
      dt = take(); dsig = take(); dy = take(); corr = take();
      n_jerk = take(); n_t = take(); n_sigma = take(); n_y = take();
      v_upper = take();
    }
  };

  // States of the point mass under W.jerk from [0, v0, a0] (velocity_qp.rollout).
  static void Rollout(const V* jerk, const Scene& sc, const Params& p, Work& W) {
    W.s[0] = V{}; W.v[0] = sc.v0; W.a[0] = sc.a0;
    for (int i = 0; i < W.n; ++i) {
      const V j = jerk[i];
      W.s[i + 1] = W.s[i] + p.t * W.v[i] + p.t2 * W.a[i] + p.t3 * j;
      W.v[i + 1] = W.v[i] + p.t * W.a[i] + p.t2 * j;
      W.a[i + 1] = W.a[i] + p.t * j;
    }
  }

  // The primal residual rp = c + sigma (11, N) of the iterate, c the inequalities (hard rows,
  // soft rows minus their slack, slack boxes: velocity_qp._inequalities), with the residual test
  // of velocity_qp._iteration in the same pass: |rp| <= kResidualStop on the hard rows,
  // kResidualStop (1 + |t|) on the soft rows and slack boxes. Returns the lanes that pass.
  static VI Residuals(const Scene& sc, const Params& p, Work& W) {
    const int n = W.n;
    const V* jerk = W.jerk;
    const V* t = W.t;
    const V* sigma = W.sigma;
    Rollout(jerk, sc, p, W);
    V* rp = W.rp;
    const V hard_tol = Splat(kResidualStop);
    VI small = VI{} - 1;
    for (int i = 0; i < n; ++i) {
      const V c_hard[3] = {W.s[i + 1] - sc.s_safe, W.v[i + 1] - sc.v_upper[i],
                           p.v_min - W.v[i + 1]};
      for (int q = 0; q < 3; ++q) {
        const int e = R(q, i);
        rp[e] = c_hard[q] + sigma[e];
        small &= Abs(rp[e]) <= hard_tol;
      }
      const V g_soft[4] = {W.a[i + 1] - p.a_max, p.a_min - W.a[i + 1], jerk[i] - p.j_max,
                           -p.j_max - jerk[i]};
      for (int q = 0; q < 4; ++q) {
        const V tq = t[S(q, i)];
        const V tol = kResidualStop * (1.f + Abs(tq));
        const int es = R(3 + q, i), eb = R(7 + q, i);
        rp[es] = (g_soft[q] - tq) + sigma[es];
        rp[eb] = -tq + sigma[eb];
        small &= (Abs(rp[es]) <= tol) & (Abs(rp[eb]) <= tol);
      }
    }
    return small;
  }

  // Backward Riccati factorisation (velocity_qp._riccati_factor).
  static void RiccatiFactor(const Params& p, Work& W) {
    const int n = W.n;
    const V t = p.t, t2 = p.t2, b1 = p.t3, b2 = p.t2, b3 = p.t;
    V pss = W.qs[n], psv = V{}, psa = V{}, pvv = W.qv[n], pva = V{}, paa = W.qa[n];
    for (int i = n - 1; i >= 0; --i) {
      const V w0 = pss * b1 + psv * b2 + psa * b3;
      const V w1 = psv * b1 + pvv * b2 + pva * b3;
      const V w2 = psa * b1 + pva * b2 + paa * b3;
      const V inv_g = 1.f / (W.r[i] + b1 * w0 + b2 * w1 + b3 * w2);
      const V h0 = w0, h1 = t * w0 + w1, h2 = t2 * w0 + t * w1 + w2;
      const V cv0 = t * pss + psv, cv1 = t * psv + pvv;
      const V ca0 = t2 * pss + t * psv + psa, ca1 = t2 * psv + t * pvv + pva;
      const V ca2 = t2 * psa + t * pva + paa;
      const V n_ss = W.qs[i] + pss - h0 * h0 * inv_g;
      const V n_sv = cv0 - h0 * h1 * inv_g;
      const V n_sa = ca0 - h0 * h2 * inv_g;
      const V n_vv = W.qv[i] + t * cv0 + cv1 - h1 * h1 * inv_g;
      const V n_va = t * ca0 + ca1 - h1 * h2 * inv_g;
      const V n_aa = W.qa[i] + t2 * ca0 + t * ca1 + ca2 - h2 * h2 * inv_g;
      pss = n_ss; psv = n_sv; psa = n_sa; pvv = n_vv; pva = n_va; paa = n_aa;
      W.h0[i] = h0; W.h1[i] = h1; W.h2[i] = h2; W.inv_g[i] = inv_g;
    }
  }

  // Solves the factored LQR for W.gs, W.gv, W.ga (N+1), W.rl (N) into W.dj, ds, dv, da
  // (velocity_qp._riccati_solve).
  static void RiccatiSolve(const Params& p, Work& W) {
    const int n = W.n;
    const V t = p.t, t2 = p.t2, t3 = p.t3, b1 = p.t3, b2 = p.t2, b3 = p.t;
    V ps = W.gs[n], pv = W.gv[n], pa = W.ga[n];
    for (int i = n - 1; i >= 0; --i) {
      const V k = -(W.rl[i] + b1 * ps + b2 * pv + b3 * pa) * W.inv_g[i];
      const V n_s = W.gs[i] + ps + W.h0[i] * k;
      const V n_v = W.gv[i] + t * ps + pv + W.h1[i] * k;
      const V n_a = W.ga[i] + t2 * ps + t * pv + pa + W.h2[i] * k;
      ps = n_s; pv = n_v; pa = n_a;
      W.k[i] = k;
    }
    V ds = V{}, dv = V{}, da = V{};
    W.ds[0] = V{}; W.dv[0] = V{}; W.da[0] = V{};
    for (int i = 0; i < n; ++i) {
      const V du = W.k[i] - (W.h0[i] * ds + W.h1[i] * dv + W.h2[i] * da) * W.inv_g[i];
      const V n_s = ds + t * dv + t2 * da + t3 * du;
      const V n_v = dv + t * da + t2 * du;
      const V n_a = da + t * du;
      ds = n_s; dv = n_v; da = n_a;
      W.dj[i] = du; W.ds[i + 1] = ds; W.dv[i + 1] = dv; W.da[i + 1] = da;
    }
  }

  // The barrier weights of every row (velocity_qp._scaling's first part) and, in the same pass,
  // the mean complementarity mu = mean(sigma * y).
  static V RowWeights(Work& W) {
    const int m = kRows * W.n;
    V acc[4] = {V{}, V{}, V{}, V{}};
    // Both reciprocals from one division, 1 / (sigma y) (each within 2 ulp of 1 / sigma and
    // 1 / y). A lane where a product leaves [1e-30, 1e30] (or is NaN) takes the two divisions
    // instead, for all its rows, in a second pass; the other lanes keep theirs, so a scene's
    // result does not depend on its lane-mates.
    VI in_range = VI{} - 1;
    auto row = [&](int i, int u) {
      const V sigma = W.sigma[i], y = W.y[i];
      const V sy = sigma * y;
      acc[u] += sy;
      in_range &= (sy > 1e-30f) & (sy < 1e30f);
      const V inv_sy = 1.f / sy;
      W.inv_sigma[i] = y * inv_sy;
      W.d[i] = y * W.inv_sigma[i];
      W.inv_y[i] = sigma * inv_sy;
    };
    int i = 0;
    for (; i + 4 <= m; i += 4)
      for (int u = 0; u < 4; ++u) row(i + u, u);
    for (; i < m; ++i) row(i, 0);
    if (!All(in_range))
      for (int e = 0; e < m; ++e) {
        const V inv_sigma = 1.f / W.sigma[e];
        W.inv_sigma[e] = in_range ? W.inv_sigma[e] : inv_sigma;
        W.d[e] = in_range ? W.d[e] : W.y[e] * inv_sigma;
        W.inv_y[e] = in_range ? W.inv_y[e] : 1.f / W.y[e];
      }
    return ((acc[0] + acc[1]) + (acc[2] + acc[3])) / float(m);
  }

  // Slack elimination and Riccati factor (velocity_qp._scaling), after RowWeights.
  static void Scaling(const Scene& sc, const Params& p, Work& W) {
    const int n = W.n;
    const V two_c2 = 2.f * p.c2;
    W.qs[0] = V{}; W.qv[0] = V{}; W.qa[0] = V{};
    for (int i = 0; i < n; ++i) {
      for (int q = 0; q < 4; ++q) {
        const int e = S(q, i);
        const V d_box = W.d[R(7 + q, i)];
        W.inv_h[e] = 1.f / (two_c2 + W.d[R(3 + q, i)] + d_box);
        W.keep[e] = (two_c2 + d_box) * W.inv_h[e];    // 1 - d_a inv_h, without its cancellation
      }
      W.qs[i + 1] = W.d[R(0, i)];
      W.qv[i + 1] = W.d[R(1, i)] + W.d[R(2, i)];
      W.qa[i + 1] = W.d[R(3, i)] * W.keep[S(0, i)] + W.d[R(4, i)] * W.keep[S(1, i)];
      W.r[i] = W.d[R(5, i)] * W.keep[S(2, i)] + W.d[R(6, i)] * W.keep[S(3, i)];
    }
    for (int i = 0; i <= n; ++i) W.track_g[i] = V{};
    W.qv[1] += 2.f * p.w_vdes;
    W.track_g[1] += 2.f * p.w_vdes * (W.v[1] - sc.v_des);
    W.qv[n] += 2.f * p.w_vterm;
    W.track_g[n] += 2.f * p.w_vterm * W.v[n];
    RiccatiFactor(p, W);
  }

  // One Newton direction (velocity_qp._direction) into W.dj, dt, dsig, dy, and the largest
  // steps to the boundary for it (velocity_qp._max_step: a_sigma, a_y), in the pass that
  // computes dsig and dy. The corrector term is corr (the predictor's dsigma * dy), or zero
  // when corr is null.
  static void Direction(V mu_target, const V* corr_term, const Params& p, Work& W, V& a_sigma,
                        V& a_y) {
    const int n = W.n;
    W.gs[0] = V{}; W.gv[0] = V{}; W.ga[0] = V{};
    for (int i = 0; i < n; ++i) {
      for (int e = R(0, i); e < R(0, i + 1); ++e) {
        const V corr = corr_term ? corr_term[e] : V{};
        W.w[e] = W.y[e] + (mu_target - corr - W.sigma[e] * W.y[e] + W.y[e] * W.rp[e]) *
                              W.inv_sigma[e];
      }
      V soft_grad[4];
      for (int q = 0; q < 4; ++q) {
        const int e = S(q, i);
        const V box_rhs = W.w[R(7 + q, i)] - p.c1 - 2.f * p.c2 * W.t[e];
        W.rhs_t[e] = W.w[R(3 + q, i)] + box_rhs;
        soft_grad[q] = kSignSoft[q] * (W.w[R(3 + q, i)] * W.keep[e] -
                                       W.d[R(3 + q, i)] * W.inv_h[e] * box_rhs);
      }
      W.gs[i + 1] = kSignHard[0] * W.w[R(0, i)];
      W.gv[i + 1] = kSignHard[1] * W.w[R(1, i)] + kSignHard[2] * W.w[R(2, i)];
      W.ga[i + 1] = soft_grad[0] + soft_grad[1];
      W.rl[i] = soft_grad[2] + soft_grad[3];
    }
    for (int i = 0; i <= n; ++i) W.gv[i] += W.track_g[i];
    RiccatiSolve(p, W);
    // The maxima of -dsig / sigma and -dy / y, NaN-propagating as jnp.max: a plain maximum
    // (vmaxps; a NaN entry leaves it as it is) and, apart, whether any entry is NaN.
    V shrink_s = Splat(-INFINITY), shrink_y = Splat(-INFINITY);
    VI nan_s = VI{}, nan_y = VI{};
    auto row = [&](int e, V dc) {
      const V dsig = -W.rp[e] - dc, dy = W.w[e] - W.y[e] + W.d[e] * dc;
      W.dsig[e] = dsig;
      W.dy[e] = dy;
      const V ss = -dsig * W.inv_sigma[e], sy = -dy * W.inv_y[e];
      shrink_s = ss > shrink_s ? ss : shrink_s;
      shrink_y = sy > shrink_y ? sy : shrink_y;
      nan_s |= ss != ss;
      nan_y |= sy != sy;
    };
    for (int i = 0; i < n; ++i) {
      const V dcomp[4] = {W.da[i + 1], W.da[i + 1], W.dj[i], W.dj[i]};
      const V dhard[3] = {W.ds[i + 1], W.dv[i + 1], W.dv[i + 1]};
      for (int q = 0; q < 3; ++q) row(R(q, i), kSignHard[q] * dhard[q]);
      for (int q = 0; q < 4; ++q) {
        const int e4 = S(q, i), es = R(3 + q, i), eb = R(7 + q, i);
        const V dt = (W.rhs_t[e4] + W.d[es] * kSignSoft[q] * dcomp[q]) * W.inv_h[e4];
        W.dt[e4] = dt;
        row(es, kSignSoft[q] * dcomp[q] - dt);
        row(eb, -dt);
      }
    }
    StepBounds(nan_s ? Splat(NAN) : shrink_s, nan_y ? Splat(NAN) : shrink_y, a_sigma, a_y);
  }

  // Largest alpha in (0, 1] with x + alpha dx >= (1 - tau) x (velocity_qp._max_step), for
  // x = sigma (into a_sigma) and x = y (into a_y), from the largest -dx / x of each (shrink_s,
  // shrink_y; a maximum, so the order in which Direction visits the rows does not matter).
  static void StepBounds(V shrink_s, V shrink_y, V& a_sigma, V& a_y) {
    a_sigma = shrink_s > Splat(kStepToBoundary) ? kStepToBoundary / shrink_s : Splat(1.f);
    a_y = shrink_y > Splat(kStepToBoundary) ? kStepToBoundary / shrink_y : Splat(1.f);
  }

  // out = x + alpha dx (m vectors); returns `ok` and-ed with the lanes where all of out is finite.
  static VI StepFinite(V* out, const V* x, V alpha, const V* dx, int m, VI ok) {
    for (int i = 0; i < m; ++i) {
      out[i] = x[i] + alpha * dx[i];
      ok &= Finite(out[i]);
    }
    return ok;
  }

  // Lane l of `dst` = lane l of `src` where `mask` is set (m vectors).
  static void Blend(V* dst, const V* src, int m, VI mask) {
    for (int i = 0; i < m; ++i) dst[i] = mask ? src[i] : dst[i];
  }

  // Starting point (velocity_qp._initial_iterate) of the lanes in `fresh`, whose jerk and duals
  // hold their warm start (cold: zero jerk, unit duals); the other lanes are left as they are.
  // One rollout: the soft rows before their slack are Residuals' rows 3..6 with t = 0.
  static void StartLanes(VI fresh, const Scene& sc, const Params& p, Work& W) {
    const int n = W.n;
    Rollout(W.jerk, sc, p, W);
    auto set = [&](int row, int i, V c) {    // sigma of row `row` at stage i, from c
      const int e = R(row, i);
      W.sigma[e] = fresh ? Max(-c, Splat(1.f)) : W.sigma[e];
      W.y[e] = fresh ? Max(W.y[e], Splat(1e-2f)) : W.y[e];
    };
    for (int i = 0; i < n; ++i) {
      const V soft[4] = {W.a[i + 1] - p.a_max, p.a_min - W.a[i + 1], W.jerk[i] - p.j_max,
                         -p.j_max - W.jerk[i]};
      set(0, i, W.s[i + 1] - sc.s_safe);
      set(1, i, W.v[i + 1] - sc.v_upper[i]);
      set(2, i, p.v_min - W.v[i + 1]);
      for (int q = 0; q < 4; ++q) {
        const V tq = Max(soft[q], V{}) + 1.f;
        W.t[S(q, i)] = fresh ? tq : W.t[S(q, i)];
        set(3 + q, i, soft[q] - tq);
        set(7 + q, i, -tq);
      }
    }
  }

  // One iteration (velocity_qp._iteration) of the lanes in `active`. Returns the lanes that
  // stop here without a step: converged at the stop test, which keeps their iterate.
  // `stepped` gets the active lanes that took a (finite) step; an active lane that did not
  // converge and is not in `stepped` would take a non-finite step, keeps its iterate and stops.
  // before_step(converged), called after the stop test, returns the lanes whose iterate must
  // survive the step (the caller writes the others out first); when every one of them steps,
  // the candidate iterate replaces the iterate by a swap of buffers.
  template <typename BeforeStep>
  static VI Iteration(VI active, const Scene& sc, const Params& p, Work& W, VI& stepped,
                      const BeforeStep& before_step) {
    const int n = W.n, m = kRows * n;
    const VI rp_small = Residuals(sc, p, W);
    V slack_cost = V{};
    for (int i = 0; i < 4 * n; ++i) slack_cost += p.c1 * W.t[i] + p.c2 * W.t[i] * W.t[i];
    // The rows' barrier weights now, in the pass that sums mu (wasted only where no lane
    // goes on to the step).
    const V mu = RowWeights(W);
    const V dv1 = W.v[1] - sc.v_des;
    const V cost = p.w_vdes * dv1 * dv1 + p.w_vterm * W.v[n] * W.v[n] + slack_cost;
    const V mu_stop = Max(Splat(kMuStop), kMuRel * Abs(cost));
    const VI converged = active & (mu <= mu_stop) & rp_small;
    active &= ~converged;
    const VI keep = before_step(converged);
    stepped = VI{};
    if (!Any(active)) return converged;
    Scaling(sc, p, W);
    // Predictor ...
    V alpha_sigma, alpha_y;
    Direction(V{}, nullptr, p, W, alpha_sigma, alpha_y);
    const V alpha = Min(alpha_sigma, alpha_y);
    V sum_aff = V{};
    for (int i = 0; i < m; ++i) {
      sum_aff += (W.sigma[i] + alpha * W.dsig[i]) * (W.y[i] + alpha * W.dy[i]);
      W.corr[i] = W.dsig[i] * W.dy[i];      // the corrector's second-order term
    }
    const V mu_aff = sum_aff / float(m);
    const V ratio = mu_aff / mu;
    const V target = Max(ratio * ratio * ratio * mu, 0.1f * mu_stop);
    // ... then the corrector, on the same factorisation.
    V a_p, a_d;
    Direction(target, W.corr, p, W, a_p, a_d);
    VI ok = StepFinite(W.n_jerk, W.jerk, a_p, W.dj, n, active);
    ok = StepFinite(W.n_t, W.t, a_p, W.dt, 4 * n, ok);
    ok = StepFinite(W.n_sigma, W.sigma, a_p, W.dsig, m, ok);
    ok = StepFinite(W.n_y, W.y, a_d, W.dy, m, ok);
    if (All(ok | ~keep)) {    // every kept lane steps: the candidate becomes the iterate
      std::swap(W.jerk, W.n_jerk);
      std::swap(W.t, W.n_t);
      std::swap(W.sigma, W.n_sigma);
      std::swap(W.y, W.n_y);
    } else {
      Blend(W.jerk, W.n_jerk, n, ok);
      Blend(W.t, W.n_t, 4 * n, ok);
      Blend(W.sigma, W.n_sigma, m, ok);
      Blend(W.y, W.n_y, m, ok);
    }
    stepped = ok;
    return converged;
  }

  static bool All(VI mask) {
    bool all = true;
    for (int l = 0; l < kLanes; ++l) all &= mask[l] != 0;
    return all;
  }

  static bool Any(VI mask) {
    bool any = false;
    for (int l = 0; l < kLanes; ++l) any |= mask[l] != 0;
    return any;
  }

  // Solves scenes [begin, end) of a scene-major batch as a stream through kLanes lanes: a lane
  // whose scene stops (converged, a non-finite step, or its budget of iterations spent) writes
  // it out and takes the next scene at once, so a batch costs about its scenes' mean iteration
  // count, not each group's maximum. Scene b's budget is min(iters, budget[b]) (iters when
  // budget is null; 0: the starting point). Every lane runs velocity_qp._iterate's sequence
  // for its own scene (starting point, then up to its budget of iterations, a stopped iterate
  // kept), and lane arithmetic does not depend on the other lanes: the result is the same bit
  // for bit as a scene solved alone.
  static void SolveRange(int64_t begin, int64_t end, int n, int iters, const int32_t* budget,
                  const float* scalars, const float* v_upper, const float* params,
                  int64_t params_stride, const float* jerk0, const float* duals0, float* jerk,
                  float* t, float* sigma, float* duals, int32_t* moved) {
    Work W(n);
    const int m = kRows * n;
    Scene sc{};
    sc.v_upper = W.v_upper;
    Params p{};
    V* pf[kParams] = {&p.t_s, &p.v_min, &p.a_min, &p.a_max, &p.j_max, &p.w_vdes, &p.w_vterm,
                      &p.c1, &p.c2};
    int64_t lane_scene[kLanes];
    int lane_iters[kLanes], lane_budget[kLanes];
    for (int l = 0; l < kLanes; ++l) lane_scene[l] = -1;
    int64_t next = begin;
    VI occupied = VI{};
    while (true) {
      // Refill the free lanes.
      VI fresh = VI{}, done = VI{};
      for (int l = 0; l < kLanes && next < end; ++l) {
        if (lane_scene[l] >= 0) continue;
        const int64_t b = next++;
        lane_scene[l] = b;
        lane_iters[l] = 0;
        lane_budget[l] = budget ? std::max(0, std::min(iters, int(budget[b]))) : iters;
        fresh[l] = -1;
        if (lane_budget[l] == 0) done[l] = -1;   // its starting point is the result
        const float* q = scalars + 4 * b;
        sc.v0[l] = q[0]; sc.a0[l] = q[1]; sc.v_des[l] = q[2]; sc.s_safe[l] = q[3];
        for (int f = 0; f < kParams; ++f) (*pf[f])[l] = params[b * params_stride + f];
        for (int i = 0; i < n; ++i) {
          W.v_upper[i][l] = v_upper[b * n + i];
          W.jerk[i][l] = jerk0 ? jerk0[b * n + i] : 0.f;      // null: the cold start
        }
        for (int q = 0; q < kRows; ++q)
          for (int i = 0; i < n; ++i)
            W.y[R(q, i)][l] = duals0 ? duals0[b * m + q * n + i] : 1.f;
      }
      if (Any(fresh)) {
        p.t = p.t_s; p.t2 = p.t_s * p.t_s / 2.f; p.t3 = p.t_s * p.t_s * p.t_s / 6.f;
        StartLanes(fresh, sc, p, W);
        occupied |= fresh;
      }
      if (!Any(occupied)) break;
      // Writes out the lanes that stopped and frees them.
      auto write_out = [&](VI lanes) {
        for (int l = 0; l < kLanes; ++l) {
          if (!lanes[l]) continue;
          const int64_t b = lane_scene[l];
          for (int i = 0; i < n; ++i) jerk[b * n + i] = W.jerk[i][l];
          for (int q = 0; q < 4; ++q)
            for (int i = 0; i < n; ++i) t[b * 4 * n + q * n + i] = W.t[S(q, i)][l];
          for (int q = 0; q < kRows; ++q)
            for (int i = 0; i < n; ++i) {
              sigma[b * m + q * n + i] = W.sigma[R(q, i)][l];
              duals[b * m + q * n + i] = W.y[R(q, i)][l];
            }
          moved[b] = lane_iters[l];
          lane_scene[l] = -1;
          occupied[l] = 0;
        }
      };
      const VI run = occupied & ~done;
      if (!Any(run)) {
        write_out(done);
        continue;
      }
      VI stepped;
      // Lanes that stop without a step (zero budget, converged) leave before the step.
      const VI converged = Iteration(run, sc, p, W, stepped, [&](VI conv) {
        write_out(done | conv);
        return occupied;
      });
      VI finished = VI{};
      for (int l = 0; l < kLanes; ++l) {
        if (!run[l] || converged[l]) continue;
        if (stepped[l] && ++lane_iters[l] < lane_budget[l]) continue;
        finished[l] = -1;   // budget spent, or a non-finite step (kept, and would be again)
      }
      write_out(finished);
    }
  }

};

constexpr int kGroup = 8;

// Scenes [begin, end): streamed through kGroup lanes, or one lane when there are fewer scenes
// (either way a scene's result is the same bit for bit).
void SolveRange(int64_t begin, int64_t end, int n, int iters, const int32_t* budget,
                const float* scalars, const float* v_upper, const float* params,
                int64_t params_stride, const float* jerk0, const float* duals0, float* jerk,
                float* t, float* sigma, float* duals, int32_t* moved) {
  if (end - begin >= kGroup)
    Lanes<kGroup>::SolveRange(begin, end, n, iters, budget, scalars, v_upper, params,
                              params_stride, jerk0, duals0, jerk, t, sigma, duals, moved);
  else
    Lanes<1>::SolveRange(begin, end, n, iters, budget, scalars, v_upper, params, params_stride,
                         jerk0, duals0, jerk, t, sigma, duals, moved);
}

}  // namespace

extern "C" {

// Plain C entry (ctypes): scalars (B, 4) [v0, a0, v_des, s_safe], v_upper (B, N), params
// (B, 9), or (9,) with params_stride 0, warm start jerk0 (B, N) and duals0 (B, 11, N) (both
// null: the cold start), budget
// (B,) iterations per scene (capped at iters; null: iters each); outputs the final iterate
// jerk (B, N), t (B, 4, N), sigma (B, 11, N), duals (B, 11, N) and the iterations that moved
// it, moved (B,).
void jax_acc_qp_solve_batch(int64_t batch, int n, int iters, const float* scalars,
                            const float* v_upper, const float* params, int64_t params_stride,
                            const float* jerk0, const float* duals0, const int32_t* budget,
                            float* jerk, float* t, float* sigma, float* duals, int32_t* moved) {
  SolveRange(0, batch, n, iters, budget, scalars, v_upper, params, params_stride, jerk0, duals0,
             jerk, t, sigma, duals, moved);
}

}  // extern "C"

namespace ffi = xla::ffi;

// XLA FFI handler. Operands, with any number of leading batch dimensions (none included):
// scalars (..., 4) [v0, a0, v_des, s_safe], v_upper (..., N), params (..., 9), jerk0 (..., N),
// duals0 (..., 11, N), budget (...) int32 (iterations per scene, capped at iters). Results:
// jerk (..., N), t (..., 4, N), sigma (..., 11, N), duals (..., 11, N), moved (...) int32.
// Attributes: iters; cold (1: jerk0 and duals0 are empty, (..., 0), and every scene starts cold:
// zero jerk, unit duals). The batch is split over XLA's intra-op thread pool (ParallelFor).
static ffi::Error QpSolveImpl(ffi::ThreadPool pool, ffi::Buffer<ffi::F32> scalars,
                              ffi::Buffer<ffi::F32> v_upper, ffi::Buffer<ffi::F32> params,
                              ffi::Buffer<ffi::F32> jerk0, ffi::Buffer<ffi::F32> duals0,
                              ffi::Buffer<ffi::S32> budget, ffi::ResultBuffer<ffi::F32> jerk,
                              ffi::ResultBuffer<ffi::F32> t,
                              ffi::ResultBuffer<ffi::F32> sigma,
                              ffi::ResultBuffer<ffi::F32> duals,
                              ffi::ResultBuffer<ffi::S32> moved, int32_t iters,
                              int32_t cold) {
  const auto dims = v_upper.dimensions();
  if (dims.size() < 1 || dims.back() < 1)
    return ffi::Error::InvalidArgument("jax_acc QP kernel: v_upper needs a stage axis");
  const int n = int(dims.back());
  const int64_t batch = int64_t(v_upper.element_count()) / n;
  if (int64_t(scalars.element_count()) != 4 * batch ||
      int64_t(params.element_count()) != kParams * batch ||
      int64_t(jerk0.element_count()) != (cold ? 0 : batch * n) ||
      int64_t(duals0.element_count()) != (cold ? 0 : batch * kRows * n) ||
      int64_t(budget.element_count()) != batch)
    return ffi::Error::InvalidArgument("jax_acc QP kernel: operand sizes do not match");
  auto run = [&](int64_t begin, int64_t end) {
    SolveRange(begin, end, n, iters, budget.typed_data(), scalars.typed_data(),
               v_upper.typed_data(),
               params.typed_data(), kParams, cold ? nullptr : jerk0.typed_data(),
               cold ? nullptr : duals0.typed_data(),
               jerk->typed_data(), t->typed_data(), sigma->typed_data(), duals->typed_data(),
               moved->typed_data());
  };
  jax_acc::ParallelFor(pool, (batch + kGroup - 1) / kGroup, [&](int64_t g0, int64_t g1) {
    run(std::min(batch, g0 * kGroup), std::min(batch, g1 * kGroup));
  });
  return ffi::Error::Success();
}

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxAccQpSolve, QpSolveImpl,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .Arg<ffi::Buffer<ffi::F32>>()   // scalars
                                  .Arg<ffi::Buffer<ffi::F32>>()   // v_upper
                                  .Arg<ffi::Buffer<ffi::F32>>()   // params
                                  .Arg<ffi::Buffer<ffi::F32>>()   // jerk0
                                  .Arg<ffi::Buffer<ffi::F32>>()   // duals0
                                  .Arg<ffi::Buffer<ffi::S32>>()   // budget
                                  .Ret<ffi::Buffer<ffi::F32>>()   // jerk
                                  .Ret<ffi::Buffer<ffi::F32>>()   // t
                                  .Ret<ffi::Buffer<ffi::F32>>()   // sigma
                                  .Ret<ffi::Buffer<ffi::F32>>()   // duals
                                  .Ret<ffi::Buffer<ffi::S32>>()   // moved
                                  .Attr<int32_t>("iters")
                                  .Attr<int32_t>("cold"));
