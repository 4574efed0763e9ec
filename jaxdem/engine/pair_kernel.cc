// The contact forces of jaxdem/engine/forces.py (``pair_forces`` and
// ``wall_forces``) as one loop over the pair list and one over the
// particle-wall list, registered with XLA through its FFI (jax.ffi); and the
// skin test's two maxima (``largest_motion``); and the member broadcasts, body
// sums and torque-free rotation of rigid aggregates (``member_motion``,
// ``body_sums``, ``rotate_bodies``), and the cell search's pair list
// (``cell_pairs``), at the end of this file.
//
// The same arithmetic as the JAX law (jaxdem/physics/contact.py, the pair
// geometry of jaxdem/engine/forces.py and the float pairs of
// jaxdem/physics/floatpair.py), evaluated per pair and accumulated into the
// per-particle force and torque as it goes: XLA's CPU backend, given the law as
// elementwise arrays, materialises each stage of it and scatters the results,
// where one pass over the pairs keeps everything in registers. The JAX law stays
// the reference (tests/test_pair_kernel.py compares the two to round-off), the
// law on other devices and the one that is differentiated (custom_jvp in
// jaxdem/engine/pair_kernel.py).
//
// Build flags matter: the float-pair sums are error-free transformations
// (Knuth; Dekker 1971) only without contraction into fused multiply-adds and
// without reassociation, so this file is compiled with -ffp-contract=off and
// never with -ffast-math (setup.py).

#include <algorithm>
#include <atomic>
#include <cmath>
#include <cstdint>
#include <cstring>
#include <functional>
#include <limits>
#include <memory>
#include <string>
#include <thread>
#include <vector>

#include "xla/ffi/api/ffi.h"

namespace ffi = xla::ffi;

namespace {

// The law is written once, on ``S``: a GCC vector of kLanes elements of type
// ``E`` (float or double), so that every operation is one SIMD instruction
// (or a few, where the target's vectors are shorter). Comparisons give lane
// masks and ``mask ? a : b`` selects per lane: the law has no branch, as in
// its JAX form, where both sides of every ``where`` are computed.
constexpr int kLanes = 8;
constexpr int kBlock = 64;  // pairs gathered, evaluated, then accumulated together
constexpr int64_t kThreadedPairs = 4096;  // fewer listed pairs: one thread

template <typename E>
struct Lanes {
  typedef E type __attribute__((vector_size(kLanes * sizeof(E))));
};

template <typename S>
struct V {
  S x, y, z;
};

template <typename S>
inline V<S> operator+(V<S> a, V<S> b) { return {a.x + b.x, a.y + b.y, a.z + b.z}; }
template <typename S>
inline V<S> operator-(V<S> a, V<S> b) { return {a.x - b.x, a.y - b.y, a.z - b.z}; }
template <typename S>
inline V<S> operator*(V<S> a, S s) { return {a.x * s, a.y * s, a.z * s}; }
template <typename S>
inline S dot(V<S> a, V<S> b) { return a.x * b.x + a.y * b.y + a.z * b.z; }
template <typename S>
inline V<S> cross(V<S> a, V<S> b) {
  return {a.y * b.z - a.z * b.y, a.z * b.x - a.x * b.z, a.x * b.y - a.y * b.x};
}
template <typename M, typename S>
inline V<S> pick(M c, V<S> a, V<S> b) {
  return {c ? a.x : b.x, c ? a.y : b.y, c ? a.z : b.z};
}
template <typename S>
inline S splat(double v) {
  return S{} + static_cast<decltype(S{}[0] + 0)>(v);
}
template <typename S>
inline S vsqrt(S a) {  // lane by lane; the compiler emits the vector square root
  S r;
  for (int i = 0; i < kLanes; ++i) r[i] = std::sqrt(a[i]);
  return r;
}
template <typename S>
inline S vabs(S a) { return a < 0 ? -a : a; }
template <typename S>
inline S vmax(S a, S b) { return a < b ? b : a; }  // std::max: a NaN ``a`` is kept
template <typename S>
inline S vmin(S a, S b) { return b < a ? b : a; }
template <typename S>
inline S sign(S x) { return x > 0 ? splat<S>(1) : (x < 0 ? splat<S>(-1) : x); }
template <typename S>
inline S safe_sqrt(S x) { return vsqrt(x > 0 ? x : S{}); }  // vec.safe_sqrt's value
template <typename S>
inline S safe_norm(V<S> a) { return safe_sqrt(dot(a, a)); }
template <typename S>
inline S safe_div(S num, S den) {  // vec.safe_div: 0 where den == 0
  const auto nonzero = den != 0;
  return nonzero ? num / (nonzero ? den : splat<S>(1)) : S{};
}
template <typename S>
inline V<S> tangent(V<S> v, V<S> n) { return v - n * dot(v, n); }

// A value and its rounding error.
template <typename S>
struct Pair {
  S hi, lo;
};

// floatpair.two_sum
template <typename S>
inline Pair<S> two_sum(S a, S b) {
  const S s = a + b;
  const S bv = s - a;
  return {s, (a - (s - bv)) + (b - bv)};
}

// floatpair.two_square (Dekker's split)
template <typename E, typename S>
inline Pair<S> two_square(S a) {
  constexpr int digits = std::numeric_limits<E>::digits;
  const S factor = splat<S>(double((1ll << ((digits + 1) / 2)) + 1));
  const S p = a * a;
  const S c = factor * a;
  const S hi = c - (c - a);
  const S lo = a - hi;
  return {p, ((hi * hi - p) + 2 * hi * lo) + lo * lo};
}

// Round half to even (as jnp.round) by the classic shift: adding and removing
// 1.5 * 2^(digits - 1) rounds to an integer in the default rounding mode.
// Values that large are integers already.
template <typename E, typename S>
inline S round_even(S v) {
  const E shift = E(1.5) * E(1ll << (std::numeric_limits<E>::digits - 1));
  const S r = (v + shift) - shift;
  return vabs(v) < E(0.25) * shift ? r : v;
}

// contact._carry: the history vector carried into the current tangent plane
template <typename S>
inline V<S> carry(V<S> vec, V<S> n, S angle) {
  const V<S> projected = tangent(vec, n);
  const V<S> turned = projected + cross(n, projected) * angle;
  return turned * safe_div(safe_norm(vec), safe_norm(turned));
}

// contact._slider, a spring-dashpot-slider capped at ``cap``: its value for the
// trial ``stiffness * state + damping`` and its state, rescaled where the cap
// holds (Cundall-Strack truncation).
template <typename S>
inline V<S> slide(V<S>& state, S stiffness, V<S> damping, S cap) {
  const V<S> trial = state * stiffness + damping;
  const S size = safe_norm(trial);
  const auto over = (size > cap) | (cap <= 0);
  const V<S> value = pick(over, trial * safe_div(cap, size), trial);
  state = pick(over, (value - damping) * safe_div(splat<S>(1), stiffness), state);
  return value;
}

template <typename E>
inline E damping_factor(E e) {
  const E log_e = std::log(e);
  return E(-2) * log_e / std::sqrt(E(M_PI * M_PI) + log_e * log_e);
}

struct Options {
  int32_t friction;  // 0 Cundall-Strack, 1 pkdgrav reset
  int32_t onset;     // 0 resolved, 1 step
  bool rolling, twisting, clip_attractive;
  int64_t groups;
  bool periodic;
  double box[3];
};

// What the law reads of a block of pairs, gathered from the particle arrays,
// and what it gives (forces, the torques on both ends, the tally, the history).
template <typename E>
struct Block {
  alignas(64) E pa[3][kBlock], pb[3][kBlock], la[3][kBlock], lb[3][kBlock], va[3][kBlock],
      vb[3][kBlock], wa[3][kBlock], wb[3][kBlock];
  alignas(64) E ra[kBlock], rb[kBlock], rla[kBlock], rlb[kBlock], ma[kBlock], mb[kBlock];
  alignas(64) E reach[kBlock];  // inf for a listed pair, 0 for an empty entry (both ends N)
  alignas(64) E hist[7][kBlock];  // slip, roll, twist: carried in, then out
  alignas(64) E f[3][kBlock], t_lo[3][kBlock], t_hi[3][kBlock], ratio[kBlock], touch[kBlock];
};

template <typename S, typename E>
inline S load(const E* p) {
  S v;
  std::memcpy(&v, p, sizeof(S));
  return v;
}
template <typename S, typename E>
inline void store(E* p, S v) {
  std::memcpy(p, &v, sizeof(S));
}

// The contact parameters of a lane (a pair list's are one material; a wall list's
// the material of each entry's wall), with the factors of the dashpots.
template <typename S>
struct Params {
  S k_n, k_t, mu_s, mu_r, mu_t, beta, fac_n, fac_t;
};

// What contact.contact_law reads of a contact (contact.ContactGeometry).
template <typename S>
struct Geometry {
  V<S> n_hat, u, w_rel, w_mean;
  S x, arm_coef, r_eff, mass;
};

// contact.contact_law, kLanes contacts at a time: the force on p, its tangential
// part, the moment, the history (carried in, then out, zero out of contact) and
// whether x > 0 (the tally's contacts).
template <typename E, bool kRolling, bool kTwisting, bool kCundall, typename S>
inline auto law(const Options& o, const Params<S>& p, E dt, const Geometry<S>& g,
                V<S>& slip, V<S>& roll, S& twist, V<S>& force, V<S>& f_t, V<S>& moment) {
  const E inf = std::numeric_limits<E>::infinity();
  const E dt_zone = o.onset == 0 ? dt : E(0);  // the plain law has no onset zone
  const E floor = o.clip_attractive ? E(0) : -inf;  // the clip of the normal force
  const E inv_dt = E(1) / dt;
  const V<S> n_hat = g.n_hat;
  const S x = g.x;
  const auto in_contact = x > 0;
  const S u_dot_n = dot(g.u, n_hat);
  const V<S> u_t = g.u - n_hat * u_dot_n;
  const S sqrt_km = vsqrt(p.k_n * g.mass);
  const S c_n = p.fac_n * sqrt_km;
  // onset "resolved": the dashpot weighted by the part of the step in contact
  const auto zone = 2 * vabs(x) < vabs(u_dot_n) * dt_zone;
  const S partial = c_n * (E(0.5) * u_dot_n + sign(u_dot_n) * x * inv_dt);
  const S damping = zone ? partial : (in_contact ? c_n * u_dot_n : S{});
  const auto touching = in_contact | zone;  // where the law acts
  const S f_n_mag = vmax(p.k_n * vmax(x, S{}) - damping, splat<S>(floor));
  const S spin_angle = dt * dot(g.w_mean, n_hat);
  slip = tangent(carry(slip, n_hat, spin_angle) + u_t * splat<S>(dt), n_hat);
  const S c_t = p.fac_t * sqrt_km;
  const V<S> f_n = n_hat * (-f_n_mag);
  const S f_n_abs = vabs(f_n_mag);
  const S cap = p.mu_s * f_n_abs;
  if (kCundall) {
    f_t = slide(slip, p.k_t, u_t * c_t, cap);
  } else {  // pkdgrav's reset rule
    const V<S> trial = slip * p.k_t + u_t * c_t;
    const auto over_cap = (safe_norm(trial) > cap) | (cap <= 0);
    const S u_t_abs = safe_norm(u_t);
    const V<S> sliding = u_t * safe_div(vmin(cap, c_t * u_t_abs), u_t_abs);
    f_t = pick(over_cap, sliding, trial);
    slip = pick(over_cap, slip * S{}, slip);
  }
  moment = f_t * S{};
  const S br = p.beta * g.r_eff;
  if (kRolling) {
    const V<S> v_r = tangent(g.w_rel, n_hat) + cross(n_hat, u_t) * g.arm_coef;
    roll = tangent(carry(roll, n_hat, spin_angle) + v_r * splat<S>(dt), n_hat);
    const S k_r = p.k_n * br * br;
    const S c_r = c_n * br * br;
    moment = moment + slide(roll, k_r, v_r * c_r, p.mu_r * br * f_n_abs);
  }
  if (kTwisting) {
    const S w_tw = dot(g.w_rel, n_hat);
    twist = twist + w_tw * dt;
    const S k_q = 2 * p.k_t * br * br;
    const S c_q = 2 * c_t * br * br;
    const S trial = k_q * twist + c_q * w_tw;
    const S cap_q = p.mu_t * br * p.mu_s * f_n_abs;
    const S m_q = vmin(vmax(trial, -cap_q), cap_q);
    twist = vabs(trial) > cap_q ? safe_div(m_q - c_q * w_tw, k_q) : twist;
    moment = moment + n_hat * m_q;
  }
  const V<S> zero = f_t * S{};
  force = pick(touching, f_n + f_t, zero);
  f_t = pick(touching, f_t, zero);
  moment = pick(touching, moment, zero);
  slip = pick(touching, slip, zero);
  roll = pick(touching, roll, zero);
  twist = touching ? twist : S{};
  return in_contact;
}

// One material's parameters in every lane (the pair list's ``par``: k_n, e_n,
// k_t, e_t, mu_s, mu_r, mu_t, beta, dt).
template <typename S, typename E>
inline Params<S> params(const E* par) {
  const E k_n = par[0], e_n = par[1], k_t = par[2], e_t = par[3];
  return {splat<S>(k_n),    splat<S>(k_t),    splat<S>(par[4]),
          splat<S>(par[5]), splat<S>(par[6]), splat<S>(par[7]),
          splat<S>(damping_factor(e_n)), splat<S>(damping_factor(e_t) * std::sqrt(k_t / k_n))};
}

// The law for the kBlock pairs of a block, kLanes at a time.
template <typename E, bool kRolling, bool kTwisting, bool kCundall>
void evaluate(const Options& o, const E* par, Block<E>& b) {
  using S = typename Lanes<E>::type;
  const Params<S> prm = params<S>(par);
  const E dt = par[8];
  // minimum image with ``over = inf`` and ``L = 0`` returns the separation itself
  const E inf = std::numeric_limits<E>::infinity();
  E over[3], box[3];
  for (int c = 0; c < 3; ++c) {
    over[c] = o.periodic ? E(o.box[c]) : inf;
    box[c] = o.periodic ? E(o.box[c]) : E(0);
  }
  auto vec = [](const E (*a)[kBlock], int j) {
    return V<S>{load<S>(&a[0][j]), load<S>(&a[1][j]), load<S>(&a[2][j])};
  };
  for (int j = 0; j < kBlock; j += kLanes) {
    // pair geometry (forces.pair_forces_law)
    const V<S> pa = vec(b.pa, j), pb = vec(b.pb, j);
    const Pair<S> dx = two_sum(pb.x, -pa.x), dy = two_sum(pb.y, -pa.y),
                  dz = two_sum(pb.z, -pa.z);
    // neighbors.minimum_image: c - L round(c / L)
    const V<S> rho_hi{dx.hi - box[0] * round_even<E>(dx.hi / over[0]),
                      dy.hi - box[1] * round_even<E>(dy.hi / over[1]),
                      dz.hi - box[2] * round_even<E>(dz.hi / over[2])};
    const V<S> rho_lo = V<S>{dx.lo, dy.lo, dz.lo} + (vec(b.lb, j) - vec(b.la, j));
    const S s_lo = load<S>(&b.ra[j]), s_hi = load<S>(&b.rb[j]);
    const Pair<S> ss = two_sum(s_lo, s_hi);
    const S s_sum = ss.hi, s_sum_lo = ss.lo + (load<S>(&b.rla[j]) + load<S>(&b.rlb[j]));
    const V<S> w_lo = vec(b.wa, j), w_hi = vec(b.wb, j);
    const V<S> dv = vec(b.vb, j) - vec(b.va, j);
    // floatpair.gap
    const Pair<S> px = two_square<E>(rho_hi.x), py = two_square<E>(rho_hi.y),
                  pz = two_square<E>(rho_hi.z);
    const Pair<S> dxy = two_sum(px.hi, py.hi);
    const Pair<S> dxyz = two_sum(dxy.hi, pz.hi);
    const S d2 = dxyz.hi;
    const S cr = rho_hi.x * rho_lo.x + rho_hi.y * rho_lo.y + rho_hi.z * rho_lo.z;
    const S d2_lo = (dxy.lo + dxyz.lo) + (px.lo + py.lo + pz.lo) + 2 * cr;
    const Pair<S> sq = two_square<E>(s_sum);
    const S s2 = sq.hi, s2_lo = sq.lo + 2 * s_sum * s_sum_lo;
    const S d = safe_sqrt(d2 + d2_lo);
    const S gap = ((s2 - d2) + (s2_lo - d2_lo)) / (s_sum + d);
    Geometry<S> g;
    g.n_hat = (rho_hi + rho_lo) * safe_div(splat<S>(1), d);
    g.x = vmin(gap, load<S>(&b.reach[j]));  // 0 for empty entries (gap = s > 0)
    const S l_lo = safe_div(s_lo * s_lo - s_hi * s_hi + d * d, 2 * d);
    const S l_hi = d - l_lo;
    g.u = dv + cross(g.n_hat, w_hi) * l_hi + cross(g.n_hat, w_lo) * l_lo;
    g.w_rel = w_hi - w_lo;
    g.w_mean = (w_lo + w_hi) * splat<S>(0.5);
    g.arm_coef = safe_div(l_lo - l_hi, 2 * l_lo * l_hi);
    g.r_eff = s_lo * s_hi / (s_lo + s_hi);
    const S ma = load<S>(&b.ma[j]), mb = load<S>(&b.mb[j]);
    g.mass = ma * mb / (ma + mb);

    V<S> slip = vec(b.hist, j);
    V<S> roll{load<S>(&b.hist[3][j]), load<S>(&b.hist[4][j]), load<S>(&b.hist[5][j])};
    S twist = load<S>(&b.hist[6][j]);
    V<S> force, f_t, moment;
    const auto in_contact = law<E, kRolling, kTwisting, kCundall>(o, prm, dt, g, slip, roll,
                                                                  twist, force, f_t, moment);
    const V<S> lever = cross(g.n_hat, f_t);
    const V<S> t_lo = lever * l_lo + moment, t_hi = lever * l_hi - moment;
    const V<S> outs[] = {force, t_lo, t_hi, slip, roll};
    E(*const rows[])[kBlock] = {b.f, b.t_lo, b.t_hi, b.hist, b.hist + 3};
    for (int k = 0; k < 5; ++k) {
      store(&rows[k][0][j], outs[k].x);
      store(&rows[k][1][j], outs[k].y);
      store(&rows[k][2][j], outs[k].z);
    }
    store(&b.hist[6][j], twist);
    // forces._tally: pairs with x > 0, and their overlap / smaller radius
    store(&b.touch[j], in_contact ? splat<S>(1) : S{});
    store(&b.ratio[j], g.x / vmin(s_lo, s_hi));
  }
}

// The operands of one call: particle columns, the pair list, the history.
template <typename E>
struct Inputs {
  int64_t n;
  const E *pos, *pos_lo, *vel, *spin, *radius, *radius_lo, *mass, *par;
  const int32_t *lo_id, *hi_id;
  const E* hist[7];
  E* out_hist[7];
};

// One contribution a half of a list defers: a row and what it adds to it.
template <typename E>
struct Spilled {
  int64_t row;
  E f[3], t[3];
};

// Where a range of a list adds its forces and torques: two arrays of (N, 3) rows,
// as the step holds them (six columns of N, stacked into rows by XLA after the
// call, were two copies of N rows per step: benchmarks/README.md, "Forces as
// rows"). The rows from ``limit`` on belong to the other half of a list split in
// two (``halves``): what this range adds to them goes, in order, to ``spill``.
template <typename E>
struct Sums {
  E *force, *torque;
  int64_t limit = std::numeric_limits<int64_t>::max();
  std::vector<Spilled<E>>* spill = nullptr;
  void add(int64_t i, const E (&f)[3], const E (&t)[3]) const {
    if (i >= limit) {
      spill->push_back({i, {f[0], f[1], f[2]}, {t[0], t[1], t[2]}});
      return;
    }
    E *fi = force + 3 * i, *ti = torque + 3 * i;
    for (int c = 0; c < 3; ++c) {
      fi[c] += f[c];
      ti[c] += t[c];
    }
  }
};

// The larger of two tallies of overlap ratios; a NaN in either wins (forces._tally
// propagates it).
template <typename E>
inline E nan_max(E a, E b) {
  return (a != a || b != b) ? std::numeric_limits<E>::quiet_NaN() : std::max(a, b);
}

// Entries [q_begin, q_end) of the pair list: the law, the history written out,
// forces and torques added into ``sums``, the tally into
// ``count`` and ``worst`` (one per group).
template <typename E, bool kRolling, bool kTwisting, bool kCundall>
void pairs(const Options& o, const Inputs<E>& in, int64_t q_begin, int64_t q_end,
           const Sums<E>& sums, int32_t* count, E* worst) {
  const int64_t n = in.n, groups = o.groups, block = n / groups;
  const E *pos = in.pos, *pos_lo = in.pos_lo, *vel = in.vel, *spin = in.spin,
          *radius = in.radius, *radius_lo = in.radius_lo, *mass = in.mass, *par = in.par;
  const int32_t *lo_id = in.lo_id, *hi_id = in.hi_id;
  const E* const* hist = in.hist;
  E* const* out_hist = in.out_hist;
  static thread_local Block<E> b;
  for (int64_t q0 = q_begin; q0 < q_end; q0 += kBlock) {
    const int m = static_cast<int>(std::min<int64_t>(kBlock, q_end - q0));
    int listed = 0;  // a block of empty entries (the lists' unused tail) gives zeros
    for (int j = 0; j < m; ++j) listed |= (lo_id[q0 + j] < n) | (hi_id[q0 + j] < n);
    if (!listed) {
      for (int k = 0; k < 7; ++k)
        if (out_hist[k]) std::memset(out_hist[k] + q0, 0, sizeof(E) * m);
      continue;
    }
    for (int j = 0; j < kBlock; ++j) {  // past the end: empty entries
      const int64_t lo = j < m ? lo_id[q0 + j] : n, hi = j < m ? hi_id[q0 + j] : n;
      const int64_t pa = std::min(lo, n - 1), pb = std::min(hi, n - 1);
      b.reach[j] = hi < n ? std::numeric_limits<E>::infinity() : E(0);
      for (int c = 0; c < 3; ++c) {
        b.pa[c][j] = pos[3 * pa + c];
        b.pb[c][j] = pos[3 * pb + c];
        b.la[c][j] = pos_lo[3 * pa + c];
        b.lb[c][j] = pos_lo[3 * pb + c];
        b.va[c][j] = vel[3 * pa + c];
        b.vb[c][j] = vel[3 * pb + c];
        b.wa[c][j] = spin[3 * pa + c];
        b.wb[c][j] = spin[3 * pb + c];
      }
      b.ra[j] = radius[pa];
      b.rb[j] = radius[pb];
      b.rla[j] = radius_lo[pa];
      b.rlb[j] = radius_lo[pb];
      b.ma[j] = mass[pa];
      b.mb[j] = mass[pb];
    }
    for (int k = 0; k < 7; ++k) {  // an absent spring is zero (its term is off)
      const int held = hist[k] ? m : 0;
      if (held) std::memcpy(b.hist[k], hist[k] + q0, sizeof(E) * held);
      std::memset(b.hist[k] + held, 0, sizeof(E) * (kBlock - held));
    }
    evaluate<E, kRolling, kTwisting, kCundall>(o, par, b);
    for (int k = 0; k < 7; ++k)
      if (out_hist[k]) std::memcpy(out_hist[k] + q0, b.hist[k], sizeof(E) * m);
    // segment sums over the pair ends (out-of-range ends dropped), and the tally;
    // the lists run lo by lo, so lo's sums are kept in registers along a run
    int64_t run = -1;
    E fl[3] = {0, 0, 0}, tl[3] = {0, 0, 0};
    auto flush = [&]() {  // the run's sums into lo's (an empty entry's are dropped)
      if (run >= 0 && run < n) sums.add(run, fl, tl);
    };
    for (int j = 0; j < m; ++j) {
      const int64_t lo = lo_id[q0 + j], hi = hi_id[q0 + j];
      if (lo != run) {
        flush();
        run = lo;
        for (int c = 0; c < 3; ++c) fl[c] = tl[c] = 0;
      }
      for (int c = 0; c < 3; ++c) {
        fl[c] += b.f[c][j];
        tl[c] += b.t_lo[c][j];
      }
      if (hi < n) sums.add(hi, {-b.f[0][j], -b.f[1][j], -b.f[2][j]},
                           {b.t_hi[0][j], b.t_hi[1][j], b.t_hi[2][j]});
      if (b.touch[j] > 0) {
        const int64_t k = groups == 1 ? 0 : std::min(lo, n - 1) / block;
        count[k] += 1;
        worst[k] = nan_max(worst[k], b.ratio[j]);
      }
    }
    flush();
  }
}

template <typename T>
inline T* data(ffi::AnyBuffer b) {
  return reinterpret_cast<T*>(b.untyped_data());
}

// Work handed to one of XLA's intra-op threads, or taken back by the calling
// thread when no worker picked it up by the time it is needed (so a busy pool
// never blocks the call). Which thread does the work never changes its results.
struct Handoff {
  std::atomic<int> state{0};  // 0 waiting, 1 taken by a worker, 2 taken back, 3 done
};

template <typename F>
void share(ffi::ThreadPool& pool, F mine, F theirs) {
  auto handoff = std::make_shared<Handoff>();
  if (pool.num_threads() > 1) {
    pool.Schedule([handoff, theirs]() {
      int waiting = 0;
      if (handoff->state.compare_exchange_strong(waiting, 1)) {
        theirs();
        handoff->state.store(3, std::memory_order_release);
      }
    });
  }
  mine();
  int waiting = 0;
  if (handoff->state.compare_exchange_strong(waiting, 2)) {
    theirs();
  } else {
    while (handoff->state.load(std::memory_order_acquire) != 3) std::this_thread::yield();
  }
}

// One member's operands and results (a batch under vmap holds several).
template <typename E>
struct Member {
  Inputs<E> x;
  int64_t p_count;
  Sums<E> sums;
  int32_t* count;
  E* worst;
};

template <typename E>
using PairsFn = void (*)(const Options&, const Inputs<E>&, int64_t, int64_t, const Sums<E>&,
                         int32_t*, E*);

// A range [begin, end) of a member's list evaluated, its sums added into the
// given results (forces and torques, counts, worst ratios).
template <typename E>
using Range = std::function<void(int64_t, int64_t, const Sums<E>&, int32_t*, E*)>;

// A member's list of ``q`` entries, ``listed`` of them before its empty tail,
// into zeroed results. It is split in two halves at a block boundary once it
// holds kThreadedPairs listed entries. The second half touches the rows from
// ``from`` on (the smallest of its entries' ends: the lists run particle by
// particle, so about the second half of the particles) and adds into them
// directly; the first half adds into the rows before ``from`` and defers what
// it adds to the later ones (the pairs across the split and, in a periodic box,
// across the boundary: a few percent of its entries for particles in
// spatial order, at most all of them otherwise), added after both halves in
// list order. The halves run on two threads (``pool``) or one; the bits are the
// same. (A scratch of the second half's rows, zeroed and added every call, held
// 12 B per sphere at 10^6 spheres: benchmarks/README.md, "Forces as rows".)
template <typename E>
void halves(int64_t n, int64_t groups, int64_t q, int64_t listed, const int32_t* ends,
            const int32_t* other_ends, const Sums<E>& sums, int32_t* count, E* worst,
            const Range<E>& range, ffi::ThreadPool* pool) {
  // rows [a, b) zeroed by the thread that adds into them (a row another core
  // zeroed is fetched from that core's cache first), each half its own
  auto zero = [&sums](int64_t a, int64_t b) {
    std::memset(sums.force + 3 * a, 0, sizeof(E) * 3 * (b - a));
    std::memset(sums.torque + 3 * a, 0, sizeof(E) * 3 * (b - a));
  };
  std::fill(count, count + groups, 0);
  std::fill(worst, worst + groups, E(0));
  if (listed < kThreadedPairs) {
    zero(0, n);
    range(0, q, sums, count, worst);
    return;
  }
  const int64_t split = std::min(q, (listed / 2 + kBlock - 1) / kBlock * kBlock);
  int64_t from = n;
  for (int64_t j = split; j < q; ++j) {
    from = std::min<int64_t>(from, ends[j]);
    if (other_ends != nullptr) from = std::min<int64_t>(from, other_ends[j]);
  }
  from = std::clamp<int64_t>(from, 0, n);
  // kept from call to call by the calling thread (its capacity reused)
  static thread_local std::vector<Spilled<E>> spill;
  spill.clear();
  const Sums<E> mine{sums.force, sums.torque, from, &spill};
  std::vector<int32_t> hcount(groups, 0);
  std::vector<E> hworst(groups, E(0));
  auto first = [&]() {
    zero(0, from);
    range(0, split, mine, count, worst);
  };
  std::function<void()> second = [&range, &zero, split, q, n, from, &sums, &hcount, &hworst]() {
    zero(from, n);
    range(split, q, sums, hcount.data(), hworst.data());
  };
  if (pool != nullptr) {
    share<std::function<void()>>(*pool, std::function<void()>(first), second);
  } else {
    first();
    second();
  }
  const Sums<E> all{sums.force, sums.torque};
  for (const Spilled<E>& s : spill) all.add(s.row, s.f, s.t);
  for (int64_t k = 0; k < groups; ++k) {
    count[k] += hcount[k];
    worst[k] = nan_max(worst[k], hworst[k]);
  }
}

template <typename E>
void member(const Options& o, PairsFn<E> run, const Member<E>& m, ffi::ThreadPool* pool) {
  const int64_t n = m.x.n;
  int64_t listed = m.p_count;
  while (listed > 0 && m.x.lo_id[listed - 1] >= n && m.x.hi_id[listed - 1] >= n) --listed;
  const Inputs<E> x = m.x;
  const Range<E> range = [o, run, x](int64_t b, int64_t e, const Sums<E>& s, int32_t* c, E* w) {
    run(o, x, b, e, s, c, w);
  };
  halves<E>(n, o.groups, m.p_count, listed, m.x.lo_id, m.x.hi_id, m.sums, m.count, m.worst, range,
            pool);
}

// A batch of members (vmap): one member on the calling thread with its list in
// halves, several shared between two threads, each member on one.
template <typename M, typename One>
void members_of(ffi::ThreadPool& pool, const std::vector<M>& members, One one) {
  if (members.size() == 1) {
    one(members[0], &pool);
    return;
  }
  const size_t mid = (members.size() + 1) / 2;
  std::function<void()> mine = [&members, one, mid]() {
    for (size_t b = 0; b < mid; ++b) one(members[b], nullptr);
  };
  auto shared = std::make_shared<std::vector<M>>(members);
  std::function<void()> theirs = [shared, one, mid]() {
    for (size_t b = mid; b < shared->size(); ++b) one((*shared)[b], nullptr);
  };
  share<std::function<void()>>(pool, mine, theirs);
}

// The operands and results every contact list shares, in the layout of both
// handlers: the particle columns (operands 0-6), the history in (9-15) and out
// (results 2-8); ``x`` is a member's Inputs or WallMember, ``q`` its list length.
template <typename E, typename X, typename In, typename Out>
void columns(X& x, In in, Out out, int64_t b, int64_t n, int64_t q) {
  x.n = n;
  x.pos = data<E>(in(0)) + b * 3 * n;
  x.pos_lo = data<E>(in(1)) + b * 3 * n;
  x.vel = data<E>(in(2)) + b * 3 * n;
  x.spin = data<E>(in(3)) + b * 3 * n;
  x.radius = data<E>(in(4)) + b * n;
  x.radius_lo = data<E>(in(5)) + b * n;
  x.mass = data<E>(in(6)) + b * n;
  // a spring the history does not hold (its term off) is an empty column: null
  for (int k = 0; k < 7; ++k) {
    const bool held = in(9 + k).element_count() > 0;
    x.hist[k] = held ? data<E>(in(9 + k)) + b * q : nullptr;
    x.out_hist[k] = held ? data<E>(*out(2 + k)) + b * q : nullptr;
  }
}

template <typename E>
ffi::Error Run(const Options& o, ffi::ThreadPool pool, ffi::RemainingArgs args,
               ffi::RemainingRets rets) {
  auto in = [&](size_t i) { return args.get<ffi::AnyBuffer>(i).value(); };
  auto out = [&](size_t i) { return rets.get<ffi::AnyBuffer>(i).value(); };
  // Under vmap every operand has a leading batch axis (vmap_method="broadcast_all").
  const auto radius_dims = in(4).dimensions();
  const bool batched = radius_dims.size() == 2;
  const int64_t batch = batched ? radius_dims[0] : 1;
  const int64_t n = radius_dims[radius_dims.size() - 1];
  const int64_t p_count = in(7).element_count() / batch;
  const int64_t groups = o.groups;
  using Pairs = PairsFn<E>;
  // the sub-models that change the work per pair are compiled apart
  static constexpr Pairs variants[8] = {
      pairs<E, false, false, false>, pairs<E, false, false, true>,
      pairs<E, false, true, false>,  pairs<E, false, true, true>,
      pairs<E, true, false, false>,  pairs<E, true, false, true>,
      pairs<E, true, true, false>,   pairs<E, true, true, true>};
  const Pairs run = variants[4 * o.rolling + 2 * o.twisting + (o.friction == 0)];
  std::vector<Member<E>> members(batch);
  for (int64_t b = 0; b < batch; ++b) {
    Member<E>& m = members[b];
    Inputs<E>& x = m.x;
    columns<E>(x, in, out, b, n, p_count);
    x.lo_id = data<int32_t>(in(7)) + b * p_count;
    x.hi_id = data<int32_t>(in(8)) + b * p_count;
    x.par = data<E>(in(16)) + b * 9;
    m.p_count = p_count;
    m.sums = {data<E>(*out(0)) + b * 3 * n, data<E>(*out(1)) + b * 3 * n};
    m.count = data<int32_t>(*out(9)) + b * groups;
    m.worst = data<E>(*out(10)) + b * groups;
  }
  members_of(pool, members, [o, run](const Member<E>& m, ffi::ThreadPool* p) {
    member<E>(o, run, m, p);
  });
  return ffi::Error::Success();
}

// The particle-wall list (forces.wall_forces): a wall is a neighbour of infinite
// mass and radius with its own material; the contact point is on the wall.
template <typename E>
struct WallBlock {
  alignas(64) E p[3][kBlock], l[3][kBlock], v[3][kBlock], w[3][kBlock];
  alignas(64) E wp[3][kBlock], wv[3][kBlock], nrm[3][kBlock];
  alignas(64) E r[kBlock], rl[kBlock], m[kBlock], valid[kBlock];
  alignas(64) E prm[8][kBlock];  // k_n, k_t, mu_s, mu_r, mu_t, beta, fac_n, fac_t
  alignas(64) E hist[7][kBlock];
  alignas(64) E f[3][kBlock], t[3][kBlock], ratio[kBlock], touch[kBlock];
};

template <typename E, bool kRolling, bool kTwisting, bool kCundall>
void evaluate_walls(const Options& o, E dt, WallBlock<E>& b) {
  using S = typename Lanes<E>::type;
  auto vec = [](const E (*a)[kBlock], int j) {
    return V<S>{load<S>(&a[0][j]), load<S>(&a[1][j]), load<S>(&a[2][j])};
  };
  for (int j = 0; j < kBlock; j += kLanes) {
    const V<S> pos = vec(b.p, j), nrm = vec(b.nrm, j), w_p = vec(b.w, j);
    const S s = load<S>(&b.r[j]), s_lo = load<S>(&b.rl[j]);
    // centre to plane as a pair; s - dist_hi is exact near contact (Sterbenz)
    const S dist_hi = dot(pos - vec(b.wp, j), nrm);
    const S dist_lo = dot(vec(b.l, j), nrm);
    const S dist = dist_hi + dist_lo;
    const auto valid = (load<S>(&b.valid[j]) > 0) & (dist > -s);
    Geometry<S> g;
    g.x = valid ? (s - dist_hi) + (s_lo - dist_lo) : -s;  // out of reach
    g.n_hat = nrm * splat<S>(-1);
    g.u = (vec(b.wv, j) - vec(b.v, j)) + cross(g.n_hat, w_p) * dist;
    g.w_rel = w_p * splat<S>(-1);
    g.w_mean = w_p * splat<S>(0.5);
    g.arm_coef = safe_div(splat<S>(-1), 2 * dist);
    g.r_eff = s;
    g.mass = load<S>(&b.m[j]);
    const Params<S> prm{load<S>(&b.prm[0][j]), load<S>(&b.prm[1][j]), load<S>(&b.prm[2][j]),
                        load<S>(&b.prm[3][j]), load<S>(&b.prm[4][j]), load<S>(&b.prm[5][j]),
                        load<S>(&b.prm[6][j]), load<S>(&b.prm[7][j])};
    V<S> slip = vec(b.hist, j);
    V<S> roll{load<S>(&b.hist[3][j]), load<S>(&b.hist[4][j]), load<S>(&b.hist[5][j])};
    S twist = load<S>(&b.hist[6][j]);
    V<S> force, f_t, moment;
    const auto in_contact = law<E, kRolling, kTwisting, kCundall>(o, prm, dt, g, slip, roll,
                                                                  twist, force, f_t, moment);
    const V<S> torque = cross(g.n_hat, f_t) * dist + moment;
    const V<S> outs[] = {force, torque, slip, roll};
    E(*const rows[])[kBlock] = {b.f, b.t, b.hist, b.hist + 3};
    for (int k = 0; k < 4; ++k) {
      store(&rows[k][0][j], outs[k].x);
      store(&rows[k][1][j], outs[k].y);
      store(&rows[k][2][j], outs[k].z);
    }
    store(&b.hist[6][j], twist);
    store(&b.touch[j], in_contact ? splat<S>(1) : S{});
    store(&b.ratio[j], g.x / s);
  }
}

// One member's wall list: operands as in WallForces, results zeroed and summed.
template <typename E>
struct WallMember {
  int64_t n, q, w;
  const E *pos, *pos_lo, *vel, *spin, *radius, *radius_lo, *mass;
  const int32_t *wall_p, *wall_w;
  const E* hist[7];
  const E *wall_pos, *wall_vel, *normal, *material;
  E dt;
  Sums<E> sums;
  E* out_hist[7];
  int32_t* count;
  E* worst;
};

template <typename E, bool kRolling, bool kTwisting, bool kCundall>
void walls(const Options& o, const WallMember<E>& x, int64_t q_begin, int64_t q_end,
           const Sums<E>& sums, int32_t* count, E* worst) {
  const int64_t n = x.n, groups = o.groups, block = n / groups;
  // per wall: its material and the factors of its dashpots (material.damping_factor)
  std::vector<E> table(8 * x.w);
  for (int64_t k = 0; k < x.w; ++k) {
    const E* mt = x.material + 8 * k;  // k_n, e_n, k_t, e_t, mu_s, mu_r, mu_t, beta
    const E row[8] = {mt[0], mt[2], mt[4], mt[5], mt[6], mt[7], damping_factor(mt[1]),
                      damping_factor(mt[3]) * std::sqrt(mt[2] / mt[0])};
    std::copy(row, row + 8, table.begin() + 8 * k);
  }
  static thread_local WallBlock<E> b;
  for (int64_t q0 = q_begin; q0 < q_end; q0 += kBlock) {
    const int m = static_cast<int>(std::min<int64_t>(kBlock, q_end - q0));
    int listed = 0;  // a block of empty entries (the list's unused tail): out of reach
    for (int j = 0; j < m; ++j) listed |= x.wall_p[q0 + j] < n;
    if (!listed) {
      for (int k = 0; k < 7; ++k)
        if (x.out_hist[k]) std::memset(x.out_hist[k] + q0, 0, sizeof(E) * m);
      continue;
    }
    for (int j = 0; j < kBlock; ++j) {  // past the end: empty entries
      const int64_t id = j < m ? x.wall_p[q0 + j] : n;
      const int64_t i = std::min(id, n - 1);
      const int64_t k = std::clamp<int64_t>(j < m ? x.wall_w[q0 + j] : 0, 0, x.w - 1);
      b.valid[j] = id < n ? E(1) : E(0);
      for (int c = 0; c < 3; ++c) {
        b.p[c][j] = x.pos[3 * i + c];
        b.l[c][j] = x.pos_lo[3 * i + c];
        b.v[c][j] = x.vel[3 * i + c];
        b.w[c][j] = x.spin[3 * i + c];
        b.wp[c][j] = x.wall_pos[3 * k + c];
        b.wv[c][j] = x.wall_vel[3 * k + c];
        b.nrm[c][j] = x.normal[3 * k + c];
      }
      b.r[j] = x.radius[i];
      b.rl[j] = x.radius_lo[i];
      b.m[j] = x.mass[i];
      for (int c = 0; c < 8; ++c) b.prm[c][j] = table[8 * k + c];
    }
    for (int k = 0; k < 7; ++k) {  // an absent spring is zero (its term is off)
      const int held = x.hist[k] ? m : 0;
      if (held) std::memcpy(b.hist[k], x.hist[k] + q0, sizeof(E) * held);
      std::memset(b.hist[k] + held, 0, sizeof(E) * (kBlock - held));
    }
    evaluate_walls<E, kRolling, kTwisting, kCundall>(o, x.dt, b);
    for (int k = 0; k < 7; ++k)
      if (x.out_hist[k]) std::memcpy(x.out_hist[k] + q0, b.hist[k], sizeof(E) * m);
    for (int j = 0; j < m; ++j) {
      const int64_t id = x.wall_p[q0 + j];
      if (id < 0 || id >= n) continue;  // segment sums drop out-of-range entries
      sums.add(id, {b.f[0][j], b.f[1][j], b.f[2][j]}, {b.t[0][j], b.t[1][j], b.t[2][j]});
      if (b.touch[j] > 0) {
        const int64_t g = groups == 1 ? 0 : id / block;
        count[g] += 1;
        worst[g] = nan_max(worst[g], b.ratio[j]);
      }
    }
  }
}

template <typename E>
using WallsFn = void (*)(const Options&, const WallMember<E>&, int64_t, int64_t,
                         const Sums<E>&, int32_t*, E*);

// A member's wall list, in halves as a pair list (``halves``).
template <typename E>
void wall_member(const Options& o, WallsFn<E> run, const WallMember<E>& x,
                 ffi::ThreadPool* pool) {
  int64_t listed = x.q;
  while (listed > 0 && x.wall_p[listed - 1] >= x.n) --listed;
  const Range<E> range = [o, run, x](int64_t b, int64_t e, const Sums<E>& s, int32_t* c, E* w) {
    run(o, x, b, e, s, c, w);
  };
  halves<E>(x.n, o.groups, x.q, listed, x.wall_p, nullptr, x.sums, x.count, x.worst, range, pool);
}

template <typename E>
ffi::Error RunWalls(const Options& o, ffi::ThreadPool pool, ffi::RemainingArgs args,
                    ffi::RemainingRets rets) {
  auto in = [&](size_t i) { return args.get<ffi::AnyBuffer>(i).value(); };
  auto out = [&](size_t i) { return rets.get<ffi::AnyBuffer>(i).value(); };
  const auto radius_dims = in(4).dimensions();
  const bool batched = radius_dims.size() == 2;  // vmap_method="broadcast_all"
  const int64_t batch = batched ? radius_dims[0] : 1;
  const int64_t n = radius_dims[radius_dims.size() - 1];
  const int64_t q = in(7).element_count() / batch;
  const int64_t w = in(16).element_count() / batch / 3;
  const int64_t groups = o.groups;
  using Fn = WallsFn<E>;
  static constexpr Fn variants[8] = {
      walls<E, false, false, false>, walls<E, false, false, true>,
      walls<E, false, true, false>,  walls<E, false, true, true>,
      walls<E, true, false, false>,  walls<E, true, false, true>,
      walls<E, true, true, false>,   walls<E, true, true, true>};
  const Fn run = variants[4 * o.rolling + 2 * o.twisting + (o.friction == 0)];
  std::vector<WallMember<E>> members(batch);
  for (int64_t b = 0; b < batch; ++b) {
    WallMember<E>& x = members[b];
    columns<E>(x, in, out, b, n, q);
    x.q = q, x.w = w;
    x.wall_p = data<int32_t>(in(7)) + b * q;
    x.wall_w = data<int32_t>(in(8)) + b * q;
    x.wall_pos = data<E>(in(16)) + b * 3 * w;
    x.wall_vel = data<E>(in(17)) + b * 3 * w;
    x.normal = data<E>(in(18)) + b * 3 * w;
    x.material = data<E>(in(19)) + b * 8 * w;
    x.dt = data<E>(in(20))[b];
    x.sums = {data<E>(*out(0)) + b * 3 * n, data<E>(*out(1)) + b * 3 * n};
    x.count = data<int32_t>(*out(9)) + b * groups;
    x.worst = data<E>(*out(10)) + b * groups;
  }
  members_of(pool, members, [o, run](const WallMember<E>& x, ffi::ThreadPool* p) {
    wall_member<E>(o, run, x, p);
  });
  return ffi::Error::Success();
}

// A handler's body at the element type of its first operand: ``run(E{})``
// with E = float or double (``what`` names the kernel in the error otherwise).
template <typename Run>
ffi::Error by_dtype(const ffi::RemainingArgs& args, const char* what, Run run) {
  auto first = args.get<ffi::AnyBuffer>(0);
  if (!first.has_value()) return first.error();
  switch (first->element_type()) {
    case ffi::DataType::F32:
      return run(float{});
    case ffi::DataType::F64:
      return run(double{});
    default:
      return ffi::Error::InvalidArgument(std::string(what) + ": float32 or float64 only");
  }
}

ffi::Error WallForces(ffi::ThreadPool pool, ffi::RemainingArgs args, ffi::RemainingRets rets,
                      int32_t friction,
                      int32_t onset, bool rolling, bool twisting, bool clip_attractive,
                      int64_t groups) {
  if (args.size() != 21 || rets.size() != 11) {
    return ffi::Error::InvalidArgument("jaxdem wall kernel: expected 21 operands and 11 results");
  }
  Options o{friction, onset, rolling, twisting, clip_attractive, groups, false, {0, 0, 0}};
  return by_dtype(args, "jaxdem wall kernel", [&](auto e) {
    return RunWalls<decltype(e)>(o, pool, args, rets);
  });
}

ffi::Error PairForces(ffi::ThreadPool pool, ffi::RemainingArgs args, ffi::RemainingRets rets,
                      int32_t friction,
                      int32_t onset, bool rolling, bool twisting, bool clip_attractive,
                      int64_t groups, bool periodic, double box_x, double box_y, double box_z) {
  if (args.size() != 17 || rets.size() != 11) {
    return ffi::Error::InvalidArgument("jaxdem pair kernel: expected 17 operands and 11 results");
  }
  Options o{friction, onset, rolling, twisting, clip_attractive, groups, periodic,
            {box_x, box_y, box_z}};
  return by_dtype(args, "jaxdem pair kernel", [&](auto e) {
    return Run<decltype(e)>(o, pool, args, rets);
  });
}

// The skin test's two maxima (jaxdem/neighbors/lists.py, ``largest_motion``):
// the largest squared displacement of a particle since the lists were built
// (minimum image when periodic) and the largest squared speed, over rows of
// positions, reference positions and velocities. XLA's CPU backend reduces the
// three components of each row in a pass of its own per maximum, at a few
// nanoseconds per particle; this is one pass, in halves on two threads.
template <typename E>
void motion_range(const E* pos, const E* ref, const E* vel, const Options& o, int64_t begin,
                  int64_t end, E* moved, E* speed) {
  E m = 0, v = 0;
  bool nan = false;
  for (int64_t i = begin; i < end; ++i) {
    E d2 = 0, v2 = 0;
    for (int c = 0; c < 3; ++c) {
      E d = pos[3 * i + c] - ref[3 * i + c];
      if (o.periodic) {
        const E box = static_cast<E>(o.box[c]);
        d = d - box * std::nearbyint(d / box);
      }
      d2 = c == 0 ? d * d : d2 + d * d;
      const E w = vel[3 * i + c];
      v2 = c == 0 ? w * w : v2 + w * w;
    }
    nan = nan || d2 != d2 || v2 != v2;
    m = std::max(m, d2);
    v = std::max(v, v2);
  }
  const E quiet = std::numeric_limits<E>::quiet_NaN();
  *moved = nan ? quiet : m;
  *speed = nan ? quiet : v;
}

template <typename E>
ffi::Error RunMotion(const Options& o, ffi::ThreadPool pool, ffi::RemainingArgs args,
                     ffi::RemainingRets rets) {
  auto in = [&](size_t i) { return args.get<ffi::AnyBuffer>(i).value(); };
  auto out = [&](size_t i) { return rets.get<ffi::AnyBuffer>(i).value(); };
  const auto dims = in(0).dimensions();
  const int64_t n = dims[dims.size() - 2];
  const int64_t batch = n == 0 ? 0 : in(0).element_count() / (3 * n);
  for (int64_t b = 0; b < batch; ++b) {
    const E* pos = data<E>(in(0)) + b * 3 * n;
    const E* ref = data<E>(in(1)) + b * 3 * n;
    const E* vel = data<E>(in(2)) + b * 3 * n;
    E* moved = data<E>(*out(0)) + b;
    E* speed = data<E>(*out(1)) + b;
    if (n < 2 * kThreadedPairs) {
      motion_range<E>(pos, ref, vel, o, 0, n, moved, speed);
      continue;
    }
    E m2 = 0, v2 = 0;
    const int64_t mid = n / 2;
    std::function<void()> first = [&]() { motion_range<E>(pos, ref, vel, o, 0, mid, moved, speed); };
    std::function<void()> second = [&]() { motion_range<E>(pos, ref, vel, o, mid, n, &m2, &v2); };
    share<std::function<void()>>(pool, first, second);
    *moved = nan_max(*moved, m2);
    *speed = nan_max(*speed, v2);
  }
  if (n == 0) {  // no particles: nothing moved (one result per member)
    const int64_t members = out(0)->element_count();
    std::fill(data<E>(*out(0)), data<E>(*out(0)) + members, E(0));
    std::fill(data<E>(*out(1)), data<E>(*out(1)) + members, E(0));
  }
  return ffi::Error::Success();
}

ffi::Error Motion(ffi::ThreadPool pool, ffi::RemainingArgs args, ffi::RemainingRets rets,
                  bool periodic, double box_x, double box_y, double box_z) {
  if (args.size() != 3 || rets.size() != 2) {
    return ffi::Error::InvalidArgument("jaxdem motion kernel: expected 3 operands and 2 results");
  }
  Options o{0, 0, false, false, false, 1, periodic, {box_x, box_y, box_z}};
  return by_dtype(args, "jaxdem motion kernel", [&](auto e) {
    return RunMotion<decltype(e)>(o, pool, args, rets);
  });
}

// The member broadcasts and body sums of rigid aggregates (jaxdem/physics/bodies.py,
// ``member_motion`` and ``body_sums``; wrapped by jaxdem/engine/body_kernel.py).
// XLA's CPU backend evaluates them as a dozen gathers, crosses and a scatter over
// the members, each its own loop; here each is one pass over the members.
//
// member_motion: operands com, com_lo, vel, spin (B, 3), quat (B, 4), offsets
// (N, 3), body (N,); results pos, pos_lo, vel, spin and the lever arm, all (N, 3).
template <typename E>
void members_move(int64_t begin, int64_t n, int64_t nb, const E* com, const E* com_lo,
                  const E* vel, const E* spin, const E* quat, const E* offsets,
                  const int32_t* body, E* pos, E* pos_lo, E* v_out, E* w_out, E* arm_out) {
  // kBlock members at a time, as the pairs: their bodies' rows gathered into
  // columns, the arithmetic on vectors of kLanes, the results scattered back to
  // rows (about 70 loads and stores a member, what it costs: 10-12 ns)
  using S = typename Lanes<E>::type;
  alignas(64) E in[19][kBlock];  // com, com_lo, vel, spin, quat (4), offset
  alignas(64) E res[15][kBlock];  // pos, pos_lo, vel, spin, arm
  for (int64_t i0 = begin; i0 < n; i0 += kBlock) {
    const int m = static_cast<int>(std::min<int64_t>(kBlock, n - i0));
    for (int j = 0; j < kBlock; ++j) {
      const int64_t i = i0 + std::min(j, m - 1);  // past the end: the last member again
      // an id out of range reads the nearest body (the ids come from
      // Simulation.create and are always in range)
      const int64_t b = std::clamp<int64_t>(body[i], 0, nb - 1);
      for (int c = 0; c < 3; ++c) {
        in[c][j] = com[3 * b + c];
        in[3 + c][j] = com_lo[3 * b + c];
        in[6 + c][j] = vel[3 * b + c];
        in[9 + c][j] = spin[3 * b + c];
        in[16 + c][j] = offsets[3 * i + c];
      }
      for (int c = 0; c < 4; ++c) in[12 + c][j] = quat[4 * b + c];
    }
    for (int j = 0; j < kBlock; j += kLanes) {
      auto row = [&](int k) {
        return V<S>{load<S>(&in[k][j]), load<S>(&in[k + 1][j]), load<S>(&in[k + 2][j])};
      };
      const S qw = load<S>(&in[12][j]);
      const V<S> u = row(13), d = row(16), w = row(9);
      // rigid.quat_rotate: t = 2 u x d; arm = d + w t + u x t
      const V<S> t = cross(u, d) * splat<S>(2);
      const V<S> arm = d + t * qw + cross(u, t);
      const V<S> c_hi = row(0), c_lo = row(3);
      const S hi_c[3] = {c_hi.x, c_hi.y, c_hi.z}, lo_c[3] = {c_lo.x, c_lo.y, c_lo.z};
      const S arm_c[3] = {arm.x, arm.y, arm.z};
      for (int c = 0; c < 3; ++c) {
        // floatpair: two_sum(com, arm), then fast_two_sum(hi, err + com_lo)
        const Pair<S> sum = two_sum(hi_c[c], arm_c[c]);
        const S lo = sum.lo + lo_c[c], p = sum.hi + lo;
        store(&res[c][j], p);
        store(&res[3 + c][j], lo - (p - sum.hi));
      }
      const V<S> outs[] = {row(6) + cross(w, arm), w, arm};
      for (int k = 0; k < 3; ++k) {
        store(&res[6 + 3 * k][j], outs[k].x);
        store(&res[7 + 3 * k][j], outs[k].y);
        store(&res[8 + 3 * k][j], outs[k].z);
      }
    }
    E* const rows[5] = {pos, pos_lo, v_out, w_out, arm_out};
    for (int k = 0; k < 5; ++k) {
      for (int j = 0; j < m; ++j) {
        for (int c = 0; c < 3; ++c) rows[k][3 * (i0 + j) + c] = res[3 * k + c][j];
      }
    }
  }
}

// body_sums: operands force, torque, arm (N, 3), body (N,); results the net force
// and the torque about the centre of mass, (B, 3) each (ids out of range dropped,
// as jax.ops.segment_sum drops them), summed member by member.
template <typename E>
void members_sum(int64_t begin, int64_t n, int64_t nb, const E* force, const E* torque,
                 const E* arm, const int32_t* body, E* f_out, E* t_out) {
  std::fill(f_out, f_out + 3 * nb, E(0));
  std::fill(t_out, t_out + 3 * nb, E(0));
  for (int64_t i = begin; i < n; ++i) {
    const int64_t b = body[i];
    if (b < 0 || b >= nb) continue;
    const E* f = force + 3 * i;
    const E* r = arm + 3 * i;
    const E c[3] = {r[1] * f[2] - r[2] * f[1], r[2] * f[0] - r[0] * f[2],
                    r[0] * f[1] - r[1] * f[0]};
    for (int k = 0; k < 3; ++k) {
      f_out[3 * b + k] += f[k];
      t_out[3 * b + k] += c[k] + torque[3 * i + k];
    }
  }
}

// Under vmap every operand and result has a leading batch axis
// (vmap_method="broadcast_all"); members are evaluated one after another. From
// kThreadedPairs members on, each is split in two halves at a block boundary,
// the second on one of XLA's threads (``share``); the second half's body sums go
// to their own rows and are added in a fixed order, so the bits do not depend on
// which thread ran what. (From 4096 rather than 8192: 3-10% off the step of the
// settled cubes, 6400 members; a split rotation of the bodies gained nothing,
// benchmarks/README.md, "The rotation in the kernel's library".)
inline int64_t member_split(int64_t n) {
  return n < kThreadedPairs ? n : (n / 2 + kBlock - 1) / kBlock * kBlock;
}

template <typename E>
ffi::Error RunMemberMotion(ffi::ThreadPool& pool, ffi::RemainingArgs args,
                           ffi::RemainingRets rets) {
  auto in = [&](size_t i) { return args.get<ffi::AnyBuffer>(i).value(); };
  auto out = [&](size_t i) { return rets.get<ffi::AnyBuffer>(i).value(); };
  const auto dims = in(6).dimensions();  // body ids: (N,) or (batch, N)
  const int64_t n = dims[dims.size() - 1];
  const int64_t batch = dims.size() == 2 ? dims[0] : 1;
  const int64_t nb = batch == 0 ? 0 : in(0).element_count() / batch / 3;
  if (nb == 0) return ffi::Error::InvalidArgument("jaxdem member kernel: no bodies");
  for (int64_t k = 0; k < batch; ++k) {
    auto range = [&, k](int64_t begin, int64_t end) {
      members_move<E>(begin, end, nb, data<E>(in(0)) + k * 3 * nb, data<E>(in(1)) + k * 3 * nb,
                      data<E>(in(2)) + k * 3 * nb, data<E>(in(3)) + k * 3 * nb,
                      data<E>(in(4)) + k * 4 * nb, data<E>(in(5)) + k * 3 * n,
                      data<int32_t>(in(6)) + k * n, data<E>(*out(0)) + k * 3 * n,
                      data<E>(*out(1)) + k * 3 * n, data<E>(*out(2)) + k * 3 * n,
                      data<E>(*out(3)) + k * 3 * n, data<E>(*out(4)) + k * 3 * n);
    };
    const int64_t split = member_split(n);
    if (split == n) {
      range(0, n);
      continue;
    }
    std::function<void()> first = [&]() { range(0, split); };
    std::function<void()> second = [&]() { range(split, n); };
    share<std::function<void()>>(pool, first, second);
  }
  return ffi::Error::Success();
}

template <typename E>
ffi::Error RunBodySums(ffi::ThreadPool& pool, ffi::RemainingArgs args, ffi::RemainingRets rets) {
  auto in = [&](size_t i) { return args.get<ffi::AnyBuffer>(i).value(); };
  auto out = [&](size_t i) { return rets.get<ffi::AnyBuffer>(i).value(); };
  const auto dims = in(3).dimensions();  // body ids: (N,) or (batch, N)
  const int64_t n = dims[dims.size() - 1];
  const int64_t batch = dims.size() == 2 ? dims[0] : 1;
  const int64_t nb = batch == 0 ? 0 : out(0)->element_count() / batch / 3;
  for (int64_t k = 0; k < batch; ++k) {
    const E *f = data<E>(in(0)) + k * 3 * n, *t = data<E>(in(1)) + k * 3 * n;
    const E* a = data<E>(in(2)) + k * 3 * n;
    const int32_t* ids = data<int32_t>(in(3)) + k * n;
    E *f_out = data<E>(*out(0)) + k * 3 * nb, *t_out = data<E>(*out(1)) + k * 3 * nb;
    const int64_t split = member_split(n);
    if (split == n) {
      members_sum<E>(0, n, nb, f, t, a, ids, f_out, t_out);
      continue;
    }
    std::vector<E> half(6 * nb);
    std::function<void()> first = [&]() { members_sum<E>(0, split, nb, f, t, a, ids, f_out, t_out); };
    std::function<void()> second = [&]() {
      members_sum<E>(split, n, nb, f, t, a, ids, half.data(), half.data() + 3 * nb);
    };
    share<std::function<void()>>(pool, first, second);
    for (int64_t i = 0; i < 3 * nb; ++i) {
      f_out[i] += half[i];
      t_out[i] += half[3 * nb + i];
    }
  }
  return ffi::Error::Success();
}

// Sine and cosine lane by lane: the angle reduced by the nearest multiple of
// pi/2 (Cody & Waite's three-part constant), then minimax polynomials on
// [-pi/4, pi/4] (the coefficients of Cephes' sinf/cosf in float, of fdlibm's
// __kernel_sin/__kernel_cos in double; Moshier 1989, Sun Microsystems 1993).
// Lanes too large for the reduction to stay exact (or not finite) take std::sin and
// std::cos.
template <typename E>
struct TrigConst;
template <>
struct TrigConst<float> {
  using Int = int32_t;
  static constexpr float p1 = 1.5703125f, p2 = 4.837512969970703125e-4f,
                         p3 = 7.54978995489188216e-8f, big = 8192.0f;
  static constexpr float s[] = {-1.6666654611e-1f, 8.3321608736e-3f, -1.9515295891e-4f};
  static constexpr float c[] = {4.166664568298827e-2f, -1.388731625493765e-3f,
                                2.443315711809948e-5f};
};
template <>
struct TrigConst<double> {
  using Int = int64_t;
  static constexpr double p1 = 1.57079632673412561417e+00, p2 = 6.07710050630396597660e-11,
                          p3 = 2.02226624879595063154e-21, big = 262144.0;
  static constexpr double s[] = {-1.66666666666666324348e-01, 8.33333333332248946124e-03,
                                 -1.98412698298579493134e-04, 2.75573137070700676789e-06,
                                 -2.50507602534068634195e-08, 1.58969099521155010221e-10};
  static constexpr double c[] = {4.16666666666666019037e-02, -1.38888888888741095749e-03,
                                 2.48015872894767294178e-05, -2.75573143513906633035e-07,
                                 2.08757232129817482790e-09, -1.13596475577881948265e-11};
};

template <typename E, typename S>
inline void sincos_lanes(S x, S& sin_x, S& cos_x) {
  using T = TrigConst<E>;
  constexpr int ns = sizeof(T::s) / sizeof(E);
  const S n = round_even<E>(x * E(2 / M_PI));
  const S r = ((x - n * T::p1) - n * T::p2) - n * T::p3;
  const S z = r * r;
  S ps = splat<S>(T::s[ns - 1]), pc = splat<S>(T::c[ns - 1]);
  for (int k = ns - 2; k >= 0; --k) {
    ps = ps * z + T::s[k];
    pc = pc * z + T::c[k];
  }
  const S sr = r + r * z * ps;
  const S cr = (E(1) - E(0.5) * z) + z * z * pc;
  // the quadrant n mod 4: swap sine and cosine where odd, then the signs
  using I = typename Lanes<typename TrigConst<E>::Int>::type;
  const I quadrant = __builtin_convertvector(n, I);
  const I odd = (quadrant & 1) != 0;
  sin_x = odd ? cr : sr;
  cos_x = odd ? sr : cr;
  sin_x = ((quadrant & 2) != 0) ? -sin_x : sin_x;
  cos_x = (((quadrant + 1) & 2) != 0) ? -cos_x : cos_x;
  const I large = !(vabs(x) < T::big);  // too large for the reduction, or not finite
  const I none{};
  if (std::memcmp(&large, &none, sizeof(I)) != 0) {
    for (int l = 0; l < kLanes; ++l) {
      if (large[l] != 0) {
        sin_x[l] = std::sin(x[l]);
        cos_x[l] = std::cos(x[l]);
      }
    }
  }
}

// rigid.rotate_bodies with the "splitting" solver (torque-free): per body, the
// turns about the principal axes in the sequence 1-2-3-2-1 (half, half, full,
// half, half steps), each exact (rigid._axis_rotation), then the quaternion
// renormalised. Operands quat (B, 4), w_body, inertia (B, 3) and the step dt ();
// results the new quat and w_body.
template <typename E>
void free_rotation(int64_t nb, E dt, const E* quat, const E* w_body, const E* inertia,
                   E* q_out, E* w_out) {
  using S = typename Lanes<E>::type;
  alignas(64) E in[10][kBlock];  // quat, w, inertia
  alignas(64) E res[7][kBlock];
  constexpr int axes[5] = {0, 1, 2, 1, 0}, kGroups = 4;
  constexpr double fractions[5] = {0.5, 0.5, 1.0, 0.5, 0.5};
  for (int64_t b0 = 0; b0 < nb; b0 += kBlock) {
    const int m = static_cast<int>(std::min<int64_t>(kBlock, nb - b0));
    for (int j = 0; j < kBlock; ++j) {
      const int64_t b = b0 + std::min(j, m - 1);  // past the end: the last body again
      for (int c = 0; c < 4; ++c) in[c][j] = quat[4 * b + c];
      for (int c = 0; c < 3; ++c) {
        in[4 + c][j] = w_body[3 * b + c];
        in[7 + c][j] = inertia[3 * b + c];
      }
    }
    // kGroups vectors of bodies side by side: each turn depends on the one before
    // (angle, sine, new momentum), so one vector alone waits on that chain
    for (int j0 = 0; j0 < kBlock; j0 += kGroups * kLanes) {
      S q[kGroups][4], ang[kGroups][3], inr[kGroups][3];
      for (int g = 0; g < kGroups; ++g) {
        const int j = j0 + g * kLanes;
        for (int c = 0; c < 4; ++c) q[g][c] = load<S>(&in[c][j]);
        for (int c = 0; c < 3; ++c) {
          inr[g][c] = load<S>(&in[7 + c][j]);
          ang[g][c] = inr[g][c] * load<S>(&in[4 + c][j]);
        }
      }
#pragma GCC unroll 5  // the axes become constants: every component stays in a register
      for (int k = 0; k < 5; ++k) {
        const int a = axes[k], i = (a + 1) % 3, l = (a + 2) % 3;
        const E h = E(fractions[k]) * dt;
#pragma GCC unroll 4
        for (int g = 0; g < kGroups; ++g) {
          S sh, ch;  // rigid._half_turn
          sincos_lanes<E>(E(0.5) * h * ang[g][a] / inr[g][a], sh, ch);
          const S co = E(1) - E(2) * sh * sh, si = E(2) * sh * ch;
          const S ai = co * ang[g][i] + si * ang[g][l], al = co * ang[g][l] - si * ang[g][i];
          ang[g][i] = ai;
          ang[g][l] = al;
          // q <- q (ch, sh e_a): rigid.quat_mul with three zero components
          S t[4] = {ch, S{}, S{}, S{}};
          t[1 + a] = sh;
          const S* p = q[g];
          const S w = p[0] * t[0] - p[1] * t[1] - p[2] * t[2] - p[3] * t[3];
          const S x = p[0] * t[1] + p[1] * t[0] + p[2] * t[3] - p[3] * t[2];
          const S y = p[0] * t[2] - p[1] * t[3] + p[2] * t[0] + p[3] * t[1];
          const S z = p[0] * t[3] + p[1] * t[2] - p[2] * t[1] + p[3] * t[0];
          q[g][0] = w, q[g][1] = x, q[g][2] = y, q[g][3] = z;
        }
      }
      for (int g = 0; g < kGroups; ++g) {
        const int j = j0 + g * kLanes;
        const S* p = q[g];
        const S norm = vsqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2] + p[3] * p[3]);
        for (int c = 0; c < 4; ++c) store(&res[c][j], p[c] / norm);
        for (int c = 0; c < 3; ++c) store(&res[4 + c][j], ang[g][c] / inr[g][c]);
      }
    }
    for (int j = 0; j < m; ++j) {
      for (int c = 0; c < 4; ++c) q_out[4 * (b0 + j) + c] = res[c][j];
      for (int c = 0; c < 3; ++c) w_out[3 * (b0 + j) + c] = res[4 + c][j];
    }
  }
}

template <typename E>
ffi::Error RunFreeRotation(ffi::RemainingArgs args, ffi::RemainingRets rets) {
  auto in = [&](size_t i) { return args.get<ffi::AnyBuffer>(i).value(); };
  auto out = [&](size_t i) { return rets.get<ffi::AnyBuffer>(i).value(); };
  const auto dims = in(0).dimensions();  // quat: (B, 4) or (batch, B, 4)
  const int64_t nb = dims.size() >= 2 ? dims[dims.size() - 2] : 0;
  const int64_t batch = dims.size() == 3 ? dims[0] : 1;
  for (int64_t k = 0; k < batch; ++k) {
    free_rotation<E>(nb, data<E>(in(3))[k], data<E>(in(0)) + k * 4 * nb,
                     data<E>(in(1)) + k * 3 * nb, data<E>(in(2)) + k * 3 * nb,
                     data<E>(*out(0)) + k * 4 * nb, data<E>(*out(1)) + k * 3 * nb);
  }
  return ffi::Error::Success();
}

ffi::Error FreeRotation(ffi::RemainingArgs args, ffi::RemainingRets rets) {
  if (args.size() != 4 || rets.size() != 2) {
    return ffi::Error::InvalidArgument("jaxdem rotation kernel: expected 4 operands and 2 results");
  }
  return by_dtype(args, "jaxdem rotation kernel", [&](auto e) {
    return RunFreeRotation<decltype(e)>(args, rets);
  });
}

ffi::Error MemberMotion(ffi::ThreadPool pool, ffi::RemainingArgs args, ffi::RemainingRets rets) {
  if (args.size() != 7 || rets.size() != 5) {
    return ffi::Error::InvalidArgument("jaxdem member kernel: expected 7 operands and 5 results");
  }
  return by_dtype(args, "jaxdem member kernel", [&](auto e) {
    return RunMemberMotion<decltype(e)>(pool, args, rets);
  });
}

ffi::Error BodySums(ffi::ThreadPool pool, ffi::RemainingArgs args, ffi::RemainingRets rets) {
  if (args.size() != 4 || rets.size() != 2) {
    return ffi::Error::InvalidArgument("jaxdem body-sum kernel: expected 4 operands and 2 results");
  }
  return by_dtype(args, "jaxdem body-sum kernel", [&](auto e) {
    return RunBodySums<decltype(e)>(pool, args, rets);
  });
}

// The cell search's pair list (jaxdem/neighbors/lists.py, ``cell_pairs``; the
// ``"cell"`` backend of ``build``): the particles binned by cell key (a stable
// counting sort, as the JAX ``argsort``), each particle's candidates read from
// its 27 neighbour cells in the same order, tested by the same mask, compacted
// into at most ``capacity`` slots (every kept candidate counted, for overflow),
// repeats from shared hash keys dropped, the large particles tested directly,
// and the slots flattened particle by particle into the pair list. XLA ran the
// 27 blocks as masked (cell_capacity, N) arrays and a sort: about 1.7 us a
// sphere for a rebuild (benchmarks/README.md, "The neighbour build in the
// kernel's library"). Same lists as the JAX search, pair for pair (a pair whose
// distance lies within an ulp of its reach may differ by how each rounds).
struct CellOptions {
  int64_t capacity, pair_capacity, cell_capacity, table_size, n_large, groups;
  bool periodic, drop_repeats;
  double box[3];
  int64_t grid[3];
  double cell_size;
};

constexpr uint32_t kHashPrimes[4] = {73856093u, 19349663u, 83492791u, 49979687u};

// XLA's float-to-int32 conversion: saturating, NaN to 0.
template <typename E>
inline int32_t to_int32(E v) {
  if (v != v) return 0;
  if (v <= E(std::numeric_limits<int32_t>::min())) return std::numeric_limits<int32_t>::min();
  if (v >= E(std::numeric_limits<int32_t>::max())) return std::numeric_limits<int32_t>::max();
  return static_cast<int32_t>(v);
}

// int32 arithmetic that wraps, as XLA's does.
inline int32_t wrap_add(int32_t a, int32_t b) {
  return static_cast<int32_t>(static_cast<uint32_t>(a) + static_cast<uint32_t>(b));
}
inline int32_t wrap_mul(int32_t a, uint32_t b) {
  return static_cast<int32_t>(static_cast<uint32_t>(a) * b);
}
inline int32_t floor_mod(int32_t a, int32_t g) {  // jnp.mod: the sign of the divisor
  const int32_t r = a % g;
  return (r != 0 && ((r < 0) != (g < 0))) ? r + g : r;
}

// lists._cell_keys for one cell.
inline int32_t cell_key(const CellOptions& o, const int32_t (&c)[3], int32_t group) {
  if (o.periodic) {
    int32_t k = group;
    for (int a = 0; a < 3; ++a) {
      const int32_t g = static_cast<int32_t>(o.grid[a]);
      k = wrap_add(wrap_mul(k, static_cast<uint32_t>(g)), floor_mod(c[a], g));
    }
    return k;
  }
  int32_t h = wrap_mul(c[0], kHashPrimes[0]) ^ wrap_mul(c[1], kHashPrimes[1]) ^
              wrap_mul(c[2], kHashPrimes[2]);
  if (o.groups > 1) h ^= wrap_mul(group, kHashPrimes[3]);
  return h & static_cast<int32_t>(o.table_size - 1);
}

template <typename E>
struct CellSearch {
  const CellOptions& o;
  int64_t n, first, per_group;
  const E *pos, *radius;
  const int32_t* body;
  E margin, box[3];
  std::vector<int32_t> cells, order, counts, starts;

  int32_t group(int64_t i) const { return o.groups > 1 ? static_cast<int32_t>(i / per_group) : 0; }

  // lists._pair_mask for candidate c of particle p (c > p and the rest)
  bool near(int64_t p, int64_t c) const {
    if (c <= p || body[c] == body[p]) return false;
    if (o.groups > 1 && group(c) != group(p)) return false;
    E d[3];
    for (int a = 0; a < 3; ++a) {
      d[a] = pos[3 * c + a] - pos[3 * p + a];
      if (o.periodic) d[a] = d[a] - box[a] * std::nearbyint(d[a] / box[a]);
    }
    const E d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
    const E reach = radius[p] + radius[c] + margin;
    return d2 < reach * reach;
  }

  // The particles binned: keys, a stable counting sort, each key's count and start.
  void bin() {
    const int64_t keys = o.periodic ? o.groups * o.grid[0] * o.grid[1] * o.grid[2] : o.table_size;
    // lists._cell_blocks: a product with the reciprocal side rounded once, as XLA
    // would make of a division by a constant anyway
    E inv_side[3];
    for (int a = 0; a < 3; ++a)
      inv_side[a] = static_cast<E>(o.periodic ? static_cast<double>(o.grid[a]) / o.box[a] : 1.0 / o.cell_size);
    cells.resize(3 * n);
    order.resize(n);
    counts.assign(keys, 0);
    starts.assign(keys, 0);
    std::vector<int32_t> key(n);
    for (int64_t i = 0; i < n; ++i) {
      int32_t c[3];
      for (int a = 0; a < 3; ++a) c[a] = cells[3 * i + a] = to_int32(std::floor(pos[3 * i + a] * inv_side[a]));
      key[i] = cell_key(o, c, group(i));
      counts[key[i]] += 1;
    }
    int32_t at = 0;
    for (int64_t k = 0; k < keys; ++k) {
      starts[k] = at;
      at += counts[k];
    }
    std::vector<int32_t> fill(starts);
    for (int64_t i = 0; i < n; ++i) order[fill[key[i]]++] = static_cast<int32_t>(i);
  }

  // The keys of the 27 cells around cell ``c`` in the order of lists._OFFSETS (the
  // x offset slowest), as cell_key gives them: each axis' three coordinates wrapped
  // (or hashed) once, not each cell's three.
  void around(const int32_t* c, int32_t group, int32_t (&keys)[27]) const {
    int32_t axis[3][3];
    for (int a = 0; a < 3; ++a) {
      if (o.periodic) {
        const int32_t g = static_cast<int32_t>(o.grid[a]), m = floor_mod(c[a], g);
        axis[a][0] = m == 0 ? g - 1 : m - 1;
        axis[a][1] = m;
        axis[a][2] = m == g - 1 ? 0 : m + 1;
      } else {
        for (int k = 0; k < 3; ++k) axis[a][k] = wrap_mul(wrap_add(c[a], k - 1), kHashPrimes[a]);
      }
    }
    const int32_t salt = o.groups > 1 ? wrap_mul(group, kHashPrimes[3]) : 0;
    const int32_t mask = static_cast<int32_t>(o.table_size - 1);
    const uint32_t g1 = static_cast<uint32_t>(o.grid[1]), g2 = static_cast<uint32_t>(o.grid[2]);
    const int32_t base = wrap_mul(group, static_cast<uint32_t>(o.grid[0]));
    for (int b = 0; b < 27; ++b) {
      const int32_t x = axis[0][b / 9], y = axis[1][b / 3 % 3], z = axis[2][b % 3];
      keys[b] = o.periodic ? wrap_add(wrap_mul(wrap_add(wrap_mul(wrap_add(base, x), g1), y), g2), z)
                           : ((x ^ y ^ z) ^ salt) & mask;
    }
  }

  // Particles [begin, end): each one's kept neighbours, in slot order, appended to
  // ``found`` and their number to ``per``; the largest count (holes included).
  int32_t search(int64_t begin, int64_t end, std::vector<int32_t>& found,
                 std::vector<int32_t>& per) const {
    const int64_t cap = o.capacity, most = o.cell_capacity;
    int32_t largest = 0;
    for (int64_t p = begin; p < end; ++p) {
      const size_t mark = found.size();
      int64_t count = 0;
      auto take = [&](int64_t c, bool repeats) {
        if (count < cap) {
          bool seen = false;
          if (repeats)
            for (size_t s = mark; s < found.size() && !seen; ++s) seen = found[s] == c;
          if (!seen) found.push_back(static_cast<int32_t>(c));
        }
        ++count;
      };
      if (p < first) {
        int32_t keys[27];
        around(&cells[3 * p], group(p), keys);
        for (int b = 0; b < 27; ++b) {
          const int32_t k = keys[b];
          const int64_t start = starts[k], stop = start + std::min<int64_t>(counts[k], most);
          for (int64_t s = start; s < stop; ++s) {
            const int64_t j = order[s];
            if (j < first && near(p, j)) take(j, o.drop_repeats);
          }
        }
      }
      for (int64_t j = first; j < n; ++j)  // the large particles, directly
        if (near(p, j)) take(j, false);
      per[p - begin] = static_cast<int32_t>(found.size() - mark);
      largest = std::max<int32_t>(largest, static_cast<int32_t>(std::min<int64_t>(
                                               count, std::numeric_limits<int32_t>::max())));
    }
    return largest;
  }
};

template <typename E>
ffi::Error RunCellPairs(const CellOptions& o, ffi::ThreadPool pool, ffi::RemainingArgs args,
                        ffi::RemainingRets rets) {
  auto in = [&](size_t i) { return args.get<ffi::AnyBuffer>(i).value(); };
  auto out = [&](size_t i) { return rets.get<ffi::AnyBuffer>(i).value(); };
  const auto dims = in(0).dimensions();  // pos: (N, 3) or (batch, N, 3)
  const int64_t n = dims[dims.size() - 2];
  const int64_t batch = n == 0 ? out(2)->element_count() : in(0).element_count() / (3 * n);
  const int64_t P = o.pair_capacity;
  for (int64_t b = 0; b < batch; ++b) {
    CellSearch<E> cs{o, n, n - o.n_large, o.groups > 1 ? n / o.groups : n,
                     data<E>(in(0)) + b * 3 * n, data<E>(in(1)) + b * n,
                     data<int32_t>(in(2)) + b * n, data<E>(in(3))[b], {}};
    for (int a = 0; a < 3; ++a) cs.box[a] = static_cast<E>(o.box[a]);
    cs.bin();
    int32_t occupancy = 0;
    for (int32_t c : cs.counts) occupancy = std::max(occupancy, c);
    // two halves of the particles on two threads, each into its own lists
    const int64_t mid = n >= 2 * kThreadedPairs ? n / 2 : n;
    std::vector<int32_t> found[2], per[2];
    int32_t largest[2] = {0, 0};
    per[0].resize(mid);
    per[1].resize(n - mid);
    std::function<void()> lower = [&]() { largest[0] = cs.search(0, mid, found[0], per[0]); };
    std::function<void()> upper = [&]() { largest[1] = cs.search(mid, n, found[1], per[1]); };
    if (mid < n) {
      share<std::function<void()>>(pool, lower, upper);
    } else {
      lower();
    }
    int32_t* lo = data<int32_t>(*out(0)) + b * P;
    int32_t* hi = data<int32_t>(*out(1)) + b * P;
    int64_t place = 0;
    for (int h = 0; h < 2; ++h) {
      const int64_t base = h == 0 ? 0 : mid;
      size_t s = 0;
      for (int64_t i = 0; i < static_cast<int64_t>(per[h].size()); ++i) {
        for (int32_t k = 0; k < per[h][i]; ++k, ++s, ++place) {
          if (place < P) {
            lo[place] = static_cast<int32_t>(base + i);
            hi[place] = found[h][s];
          }
        }
      }
    }
    for (int64_t q = std::min(place, P); q < P; ++q) lo[q] = hi[q] = static_cast<int32_t>(n);
    data<int32_t>(*out(2))[b] = static_cast<int32_t>(place);
    data<int32_t>(*out(3))[b] = std::max(largest[0], largest[1]);
    data<int32_t>(*out(4))[b] = occupancy;
  }
  if (n == 0) {
    std::fill(data<int32_t>(*out(0)), data<int32_t>(*out(0)) + out(0)->element_count(), 0);
    std::fill(data<int32_t>(*out(1)), data<int32_t>(*out(1)) + out(1)->element_count(), 0);
  }
  return ffi::Error::Success();
}

ffi::Error CellPairs(ffi::ThreadPool pool, ffi::RemainingArgs args, ffi::RemainingRets rets,
                     int64_t capacity, int64_t pair_capacity, int64_t cell_capacity,
                     int64_t table_size, int64_t n_large, int64_t groups, bool periodic,
                     bool drop_repeats, double box_x, double box_y, double box_z, int64_t grid_x,
                     int64_t grid_y, int64_t grid_z, double cell_size) {
  if (args.size() != 4 || rets.size() != 5) {
    return ffi::Error::InvalidArgument("jaxdem cell search: expected 4 operands and 5 results");
  }
  CellOptions o{capacity, pair_capacity, cell_capacity, table_size, n_large, groups, periodic,
                drop_repeats, {box_x, box_y, box_z}, {grid_x, grid_y, grid_z}, cell_size};
  return by_dtype(args, "jaxdem cell search", [&](auto e) {
    return RunCellPairs<decltype(e)>(o, pool, args, rets);
  });
}

}  // namespace

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxdemPairForces, PairForces,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .RemainingArgs()
                                  .RemainingRets()
                                  .Attr<int32_t>("friction")
                                  .Attr<int32_t>("onset")
                                  .Attr<bool>("rolling")
                                  .Attr<bool>("twisting")
                                  .Attr<bool>("clip_attractive")
                                  .Attr<int64_t>("groups")
                                  .Attr<bool>("periodic")
                                  .Attr<double>("box_x")
                                  .Attr<double>("box_y")
                                  .Attr<double>("box_z"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxdemWallForces, WallForces,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .RemainingArgs()
                                  .RemainingRets()
                                  .Attr<int32_t>("friction")
                                  .Attr<int32_t>("onset")
                                  .Attr<bool>("rolling")
                                  .Attr<bool>("twisting")
                                  .Attr<bool>("clip_attractive")
                                  .Attr<int64_t>("groups"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxdemLargestMotion, Motion,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .RemainingArgs()
                                  .RemainingRets()
                                  .Attr<bool>("periodic")
                                  .Attr<double>("box_x")
                                  .Attr<double>("box_y")
                                  .Attr<double>("box_z"));

XLA_FFI_DEFINE_HANDLER_SYMBOL(
    JaxdemMemberMotion, MemberMotion,
    ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().RemainingArgs().RemainingRets());

XLA_FFI_DEFINE_HANDLER_SYMBOL(
    JaxdemBodySums, BodySums,
    ffi::Ffi::Bind().Ctx<ffi::ThreadPool>().RemainingArgs().RemainingRets());

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxdemFreeRotation, FreeRotation,
                              ffi::Ffi::Bind().RemainingArgs().RemainingRets());

XLA_FFI_DEFINE_HANDLER_SYMBOL(JaxdemCellPairs, CellPairs,
                              ffi::Ffi::Bind()
                                  .Ctx<ffi::ThreadPool>()
                                  .RemainingArgs()
                                  .RemainingRets()
                                  .Attr<int64_t>("capacity")
                                  .Attr<int64_t>("pair_capacity")
                                  .Attr<int64_t>("cell_capacity")
                                  .Attr<int64_t>("table_size")
                                  .Attr<int64_t>("n_large")
                                  .Attr<int64_t>("groups")
                                  .Attr<bool>("periodic")
                                  .Attr<bool>("drop_repeats")
                                  .Attr<double>("box_x")
                                  .Attr<double>("box_y")
                                  .Attr<double>("box_z")
                                  .Attr<int64_t>("grid_x")
                                  .Attr<int64_t>("grid_y")
                                  .Attr<int64_t>("grid_z")
                                  .Attr<double>("cell_size"));
