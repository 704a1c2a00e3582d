/*
 * geoanim.core._ckernel: compiled kernels of geoanim.core.geodesic (optional).
 *
 * Plain CPython C API and the buffer protocol (no NumPy headers).  Every
 * function works elementwise on flat, C-contiguous float64 buffers; each
 * element's result depends only on that element (no threads, no reductions
 * across elements), so results are deterministic and independent of the batch.
 * The arithmetic follows geodesic.py's NumPy code expression by expression
 * (same evaluation order, no fast-math, no FMA contraction), so both paths
 * agree to rounding (~1e-15); see docs/geodesic.md.
 *
 *   exp(P, V, B, G, S, T, normalize, OUT, BAD) -> (code, nbad)
 *   log(P, Q, B, G, S, tol, max_iter, normalize, V, ST) -> (code, nrejected)
 *   prep(P, V, B, G, S, normalize, CONST) -> code
 *   prep_eval(CONST, IDX, T, OUT, BAD) -> (code, nbad)
 *   forward(PARENTS, ROT, TRA, WROT, POS) -> 0
 *       forward kinematics without scales (kinematics.forward): world rotations and positions.
 *   shell_points(POS, WROT, SHELL, OUT) -> 0
 *       the joint origin and the three shell points of kinematics.points (k = 4, no scales).
 *   joint_errors(PARENTS, ROT, TRA, REF, shell, K, OUT) -> code
 *       forward kinematics without scales and the per-joint error against the source
 *       points REF (N*J*K*3; K = 1: the origin, K = 4: origin and the three shell points
 *       at distance shell): OUT (N*J) = max_k |x_k - REF_k|; the arithmetic of
 *       kinematics.forward, metrics.shell_points and metrics.joint_max_errors.
 *
 * P, Q (n*4), V (n*3), OUT (n*4 / m*4), CONST (n*PREP_NC) float64; B, G, T
 * float64 of n (or 1) values, or Python floats; S any integer/bool buffer of n
 * (or 1) values, or a Python int; BAD, ST 1-byte buffers (int8/bool).  code 0:
 * fine; 1 non-finite input, 2 non-unit quaternion, 3 beta/gamma not > 0,
 * 4 side not 0/1, 5 index out of range: the caller re-validates in Python and
 * raises.  BAD[i] = 1: the exact solution was not finite (degenerate corner),
 * the caller recomputes that element with the NumPy path.  ST[i] = 1: the log
 * of element i was accepted here (converged, energy within the
 * one-parameter-subgroup bound, not suspect); ST[i] = 0: the caller solves it
 * with the full NumPy shooting (continuations, long way round, restarts).
 */
#define PY_SSIZE_T_CLEAN
#include <Python.h>
#include <math.h>
#include <string.h>
#include <stdint.h>

#define PI 3.141592653589793

/* Gauss-Legendre nodes/weights (numpy.polynomial.legendre.leggauss) and the
   trapezoid tables sin(k pi / N)^2 of geodesic.py, the same double values. */
static const double GLX6[6] = {
    -0.9324695142031519, -0.6612093864662645, -0.2386191860831969, 0.2386191860831969,
    0.6612093864662645, 0.9324695142031519};
static const double GLW6[6] = {
    0.17132449237917027, 0.3607615730481387, 0.46791393457269104, 0.46791393457269104,
    0.3607615730481387, 0.17132449237917027};
static const double GLX10[10] = {
    -0.9739065285171717, -0.8650633666889845, -0.6794095682990244, -0.4333953941292472,
    -0.14887433898163122, 0.14887433898163122, 0.4333953941292472, 0.6794095682990244,
    0.8650633666889845, 0.9739065285171717};
static const double GLW10[10] = {
    0.06667134430868814, 0.1494513491505804, 0.219086362515982, 0.2692667193099965,
    0.2955242247147528, 0.2955242247147528, 0.2692667193099965, 0.219086362515982,
    0.1494513491505804, 0.06667134430868814};
static const double GLX20[20] = {
    -0.993128599185095, -0.9639719272779138, -0.912234428251326, -0.8391169718222188,
    -0.7463319064601508, -0.636053680726515, -0.5108670019508271, -0.37370608871541955,
    -0.22778585114164507, -0.07652652113349734, 0.07652652113349734, 0.22778585114164507,
    0.37370608871541955, 0.5108670019508271, 0.636053680726515, 0.7463319064601508,
    0.8391169718222188, 0.912234428251326, 0.9639719272779138, 0.993128599185095};
static const double GLW20[20] = {
    0.017614007139150893, 0.040601429800386446, 0.06267204833410879, 0.08327674157670471,
    0.1019301198172407, 0.1181945319615186, 0.1316886384491769, 0.1420961093183824,
    0.14917298647260424, 0.15275338713072628, 0.15275338713072628, 0.14917298647260424,
    0.1420961093183824, 0.1316886384491769, 0.1181945319615186, 0.1019301198172407,
    0.08327674157670471, 0.06267204833410879, 0.040601429800386446, 0.017614007139150893};
static const double GLX40[40] = {
    -0.9982377097105591, -0.990726238699457, -0.9772599499837743, -0.9579168192137917,
    -0.9328128082786765, -0.9020988069688742, -0.8659595032122595, -0.8246122308333117,
    -0.7783056514265194, -0.7273182551899271, -0.6719566846141796, -0.6125538896679802,
    -0.5494671250951282, -0.4830758016861787, -0.413779204371605, -0.3419940908257585,
    -0.2681521850072537, -0.1926975807013711, -0.11608407067525521, -0.038772417506050816,
    0.038772417506050816, 0.11608407067525521, 0.1926975807013711, 0.2681521850072537,
    0.3419940908257585, 0.413779204371605, 0.4830758016861787, 0.5494671250951282,
    0.6125538896679802, 0.6719566846141796, 0.7273182551899271, 0.7783056514265194,
    0.8246122308333117, 0.8659595032122595, 0.9020988069688742, 0.9328128082786765,
    0.9579168192137917, 0.9772599499837743, 0.990726238699457, 0.9982377097105591};
static const double GLW40[40] = {
    0.004521277098536349, 0.010498284531153814, 0.016421058381906828, 0.022245849194166653,
    0.027937006980023434, 0.03346019528254789, 0.03878216797447219, 0.04387090818567321,
    0.04869580763507193, 0.0532278469839367, 0.05743976909939129, 0.061306242492928834,
    0.06480401345660076, 0.06791204581523368, 0.07061164739128656, 0.07288658239580377,
    0.07472316905796794, 0.07611036190062598, 0.07703981816424763, 0.07750594797842451,
    0.07750594797842451, 0.07703981816424763, 0.07611036190062598, 0.07472316905796794,
    0.07288658239580377, 0.07061164739128656, 0.06791204581523368, 0.06480401345660076,
    0.061306242492928834, 0.05743976909939129, 0.0532278469839367, 0.04869580763507193,
    0.04387090818567321, 0.03878216797447219, 0.03346019528254789, 0.027937006980023434,
    0.022245849194166653, 0.016421058381906828, 0.010498284531153814, 0.004521277098536349};
static const double GLX32[32] = {
    -0.9972638618494816, -0.9856115115452684, -0.9647622555875064, -0.9349060759377397,
    -0.8963211557660521, -0.84936761373257, -0.7944837959679424, -0.7321821187402897,
    -0.6630442669302152, -0.5877157572407623, -0.5068999089322294, -0.42135127613063533,
    -0.33186860228212767, -0.23928736225213706, -0.1444719615827965, -0.048307665687738324,
    0.048307665687738324, 0.1444719615827965, 0.23928736225213706, 0.33186860228212767,
    0.42135127613063533, 0.5068999089322294, 0.5877157572407623, 0.6630442669302152,
    0.7321821187402897, 0.7944837959679424, 0.84936761373257, 0.8963211557660521,
    0.9349060759377397, 0.9647622555875064, 0.9856115115452684, 0.9972638618494816};
static const double GLW32[32] = {
    0.007018610009470506, 0.016274394730905743, 0.025392065309262024, 0.034273862913021765,
    0.042835898022226836, 0.05099805926237609, 0.058684093478535565, 0.06582222277636168,
    0.07234579410884834, 0.07819389578707023, 0.08331192422694671, 0.08765209300440378,
    0.09117387869576378, 0.09384439908080451, 0.09563872007927471, 0.09654008851472766,
    0.09654008851472766, 0.09563872007927471, 0.09384439908080451, 0.09117387869576378,
    0.08765209300440378, 0.08331192422694671, 0.07819389578707023, 0.07234579410884834,
    0.06582222277636168, 0.058684093478535565, 0.05099805926237609, 0.042835898022226836,
    0.034273862913021765, 0.025392065309262024, 0.016274394730905743, 0.007018610009470506};
static const double TRAP16[16] = {
    0.0, 0.03806023374435662, 0.14644660940672624, 0.3086582838174551,
    0.4999999999999999, 0.6913417161825449, 0.8535533905932737, 0.9619397662556434,
    1.0, 0.9619397662556434, 0.8535533905932737, 0.6913417161825453,
    0.5000000000000001, 0.3086582838174551, 0.14644660940672632, 0.038060233744356756};
static const double TRAP32[32] = {
    0.0, 0.009607359798384776, 0.03806023374435662, 0.08426519384872735,
    0.14644660940672624, 0.22221488349019888, 0.3086582838174551, 0.40245483899193585,
    0.4999999999999999, 0.5975451610080642, 0.6913417161825449, 0.777785116509801,
    0.8535533905932737, 0.9157348061512728, 0.9619397662556434, 0.9903926402016151,
    1.0, 0.9903926402016153, 0.9619397662556434, 0.9157348061512728,
    0.8535533905932737, 0.7777851165098012, 0.6913417161825453, 0.5975451610080643,
    0.5000000000000001, 0.40245483899193585, 0.3086582838174551, 0.22221488349019908,
    0.14644660940672632, 0.0842651938487274, 0.038060233744356756, 0.00960735979838482};
static const double TRAP64[64] = {
    0.0, 0.002407636663901557, 0.009607359798384776, 0.021529832133895567,
    0.03806023374435662, 0.059039367825822475, 0.08426519384872735, 0.11349477331863152,
    0.14644660940672624, 0.18280335791817726, 0.22221488349019888, 0.2643016315870011,
    0.3086582838174551, 0.3548576613727688, 0.40245483899193585, 0.4509914298352196,
    0.4999999999999999, 0.5490085701647803, 0.5975451610080642, 0.645142338627231,
    0.6913417161825449, 0.735698368412999, 0.777785116509801, 0.8171966420818227,
    0.8535533905932737, 0.8865052266813686, 0.9157348061512728, 0.9409606321741775,
    0.9619397662556434, 0.9784701678661045, 0.9903926402016151, 0.9975923633360985,
    1.0, 0.9975923633360985, 0.9903926402016153, 0.9784701678661045,
    0.9619397662556434, 0.9409606321741775, 0.9157348061512728, 0.8865052266813686,
    0.8535533905932737, 0.817196642081823, 0.7777851165098012, 0.735698368412999,
    0.6913417161825453, 0.6451423386272312, 0.5975451610080643, 0.5490085701647801,
    0.5000000000000001, 0.4509914298352199, 0.40245483899193585, 0.354857661372769,
    0.3086582838174551, 0.2643016315870012, 0.22221488349019908, 0.1828033579181772,
    0.14644660940672632, 0.11349477331863171, 0.0842651938487274, 0.05903936782582257,
    0.038060233744356756, 0.021529832133895584, 0.00960735979838482, 0.002407636663901552};

/* ------------------------------------------------------------------------ */
/* small helpers with NumPy semantics                                       */
/* ------------------------------------------------------------------------ */

static inline double nmin(double a, double b) { return (a != a) ? a : ((b != b) ? b : (a < b ? a : b)); }
static inline double nmax(double a, double b) { return (a != a) ? a : ((b != b) ? b : (a > b ? a : b)); }
static inline double nsign(double x) { return x > 0 ? 1.0 : (x < 0 ? -1.0 : x); }
/* np.round: half to even (default rounding mode) */
static inline double nround(double x) { return nearbyint(x); }
static inline int finite4(const double *q) { return isfinite(q[0]) && isfinite(q[1]) && isfinite(q[2]) && isfinite(q[3]); }

typedef struct { double w, x, y, z; } quat;

static inline quat qmul(quat a, quat b)
{
    quat r;
    r.w = a.w * b.w - a.x * b.x - a.y * b.y - a.z * b.z;
    r.x = a.w * b.x + a.x * b.w + a.y * b.z - a.z * b.y;
    r.y = a.w * b.y - a.x * b.z + a.y * b.w + a.z * b.x;
    r.z = a.w * b.z + a.x * b.y - a.y * b.x + a.z * b.w;
    return r;
}

static inline quat qconj(quat a) { quat r = {a.w, -a.x, -a.y, -a.z}; return r; }

static inline quat qexp3(double x, double y, double z)
{
    double th2 = x * x + y * y + z * z;
    double th = sqrt(th2), s, c;
    if (th < 1e-3) {
        s = 0.5 - th2 / 48.0 + th2 * th2 / 3840.0;
        c = 1.0 - th2 / 8.0 + th2 * th2 / 384.0;
    } else {
        s = sin(0.5 * th) / th;
        c = cos(0.5 * th);
    }
    quat r = {c, s * x, s * y, s * z};
    return r;
}

static inline void qlog3(quat q, double *o)
{
    double sgn = q.w < 0 ? -1.0 : 1.0;
    double w = q.w * sgn;
    double n = sqrt(q.x * q.x + q.y * q.y + q.z * q.z);
    double th = 2.0 * atan2(n, w);
    double f = (n < 1e-8 ? 2.0 / nmax(w, 1e-300) : th / n) * sgn;
    o[0] = f * q.x; o[1] = f * q.y; o[2] = f * q.z;
}

static inline double norm3(const double *f) { return sqrt(f[0] * f[0] + f[1] * f[1] + f[2] * f[2]); }

/* ------------------------------------------------------------------------ */
/* exp from the identity: symmetric top                                     */
/* ------------------------------------------------------------------------ */

static quat exp_sym(double ux, double uy, double uz, double I1, double I2, double I3, int c)
{
    double Ip = c == 0 ? I2 : I1;
    double Ic = c == 0 ? I1 : (c == 1 ? I2 : I3);
    double mx = I1 * ux, my = I2 * uy, mz = I3 * uz;
    double Mc = c == 0 ? mx : (c == 1 ? my : mz);
    double w = (1.0 / Ic - 1.0 / Ip) * Mc;
    quat a = qexp3(mx / Ip, my / Ip, mz / Ip);
    quat b = qexp3(c == 0 ? w : 0.0, c == 1 ? w : 0.0, c == 2 ? w : 0.0);
    return qmul(a, b);
}

/* ------------------------------------------------------------------------ */
/* Jacobi elliptic functions, K(m), Carlson R_F, R_J                        */
/* ------------------------------------------------------------------------ */

static void sncndn(double x, double m, double *S, double *C, double *D)
{
    int k;
    double y;
    double ax = fabs(x);
    if (ax <= 3.2) {
        k = 6;
        y = x * (1.0 / 64.0);
    } else {
        double kk = nmax(ceil(log2(nmax(ax, 1e-300) / 0.05)), 0.0);
        if (!(kk <= 2000.0)) { *S = *C = *D = NAN; return; }     /* not finite */
        k = (int)kk;
        y = x * exp2(-kk);
    }
    double y2 = y * y, m2 = m * m, m3 = m2 * m;
    double s = y * (1.0 - y2 * ((1.0 + m) / 6.0 - y2 * ((1.0 + 14.0 * m + m2) / 120.0
               - y2 * ((1.0 + 135.0 * m + 135.0 * m2 + m3) / 5040.0
               - y2 * (1.0 + 1228.0 * m + 5478.0 * m2 + 1228.0 * m3 + m2 * m2) / 362880.0))));
    double c = 1.0 - y2 * (0.5 - y2 * ((1.0 + 4.0 * m) / 24.0 - y2 * ((1.0 + 44.0 * m + 16.0 * m2) / 720.0
               - y2 * (1.0 + 408.0 * m + 912.0 * m2 + 64.0 * m3) / 40320.0)));
    double d = 1.0 - m * y2 * (0.5 - y2 * ((4.0 + m) / 24.0 - y2 * ((16.0 + 44.0 * m + m2) / 720.0
               - y2 * (64.0 + 912.0 * m + 408.0 * m2 + m3) / 40320.0)));
    for (int it = 0; it < k; it++) {
        double s2 = s * s, cc = c * c, dd = d * d;
        double s2dd = s2 * dd;
        double den = 1.0 / (cc + s2dd);
        double sn = 2.0 * s * c * d * den;
        double cn = (cc - s2dd) * den;
        double dn = (dd - m * s2 * cc) * den;
        s = sn; c = cn; d = dn;
    }
    *S = s; *C = c; *D = d;
}

static inline void add_step(double *s, double *c, double *d, double *dphi,
                            double sv, double cv, double dv, double m, double m1)
{
    double S = *s, Cc = *c, Dd = *d;
    double den = 1.0 / (Cc * Cc + (S * S) * (cv * cv + m1 * (sv * sv)));
    double s1 = (S * cv * dv + sv * Cc * Dd) * den;
    double c1 = (Cc * cv - S * Dd * sv * dv) * den;
    double d1 = (Dd * dv - m * S * Cc * sv * cv) * den;
    *dphi = atan2(s1 * Cc - c1 * S, c1 * Cc + s1 * S);
    *s = s1; *c = c1; *d = d1;
}

/* K(m) from p = 1 - m by the arithmetic-geometric mean; inf for p = 0 */
static double ellipkm1(double p)
{
    if (!(p > 0)) return p == 0 ? INFINITY : NAN;
    double a = 1.0, b = sqrt(p);
    for (int i = 0; i < 60; i++) {
        double an = 0.5 * (a + b);
        if (fabs(a - b) <= 1e-15 * a) { a = an; break; }
        b = sqrt(a * b);
        a = an;
    }
    return PI / (2.0 * a);
}

/* Carlson's duplication algorithms (Carlson 1995), relative error ~1e-16 */
static double carlson_rf(double x, double y, double z)
{
    double A0 = (x + y + z) / 3.0, A = A0;
    double Q = nmax(nmax(fabs(A0 - x), fabs(A0 - y)), fabs(A0 - z)) * 468.0;   /* (3 r)^(-1/6), r = 1.1e-16 */
    double fac = 1.0;
    double xm = x, ym = y, zm = z;
    for (int it = 0; it < 200 && Q * fac >= fabs(A); it++) {
        double sx = sqrt(xm), sy = sqrt(ym), sz = sqrt(zm);
        double lam = sx * sy + sx * sz + sy * sz;
        xm = 0.25 * (xm + lam); ym = 0.25 * (ym + lam); zm = 0.25 * (zm + lam);
        A = 0.25 * (A + lam);
        fac *= 0.25;
    }
    double X = (A0 - x) * fac / A, Y = (A0 - y) * fac / A, Z = -(X + Y);
    double E2 = X * Y - Z * Z, E3 = X * Y * Z;
    return (1.0 - E2 / 10.0 + E3 / 14.0 + E2 * E2 / 24.0 - 3.0 * E2 * E3 / 44.0) / sqrt(A);
}

static double rc1(double e)     /* R_C(1, 1 + e), e > -1 */
{
    if (fabs(e) < 1e-4) return 1.0 - e / 3.0 + e * e / 5.0 - e * e * e / 7.0 + e * e * e * e / 9.0;
    if (e > 0) { double r = sqrt(e); return atan(r) / r; }
    double r = sqrt(-e);
    return atanh(r) / r;
}

static double carlson_rj(double x, double y, double z, double p)
{
    double A0 = (x + y + z + 2.0 * p) / 5.0, A = A0;
    double delta = (p - x) * (p - y) * (p - z);
    double Q = nmax(nmax(fabs(A0 - x), fabs(A0 - y)), nmax(fabs(A0 - z), fabs(A0 - p))) * 592.0;  /* (r/4)^(-1/6) */
    double fac = 1.0, sum = 0.0;
    double xm = x, ym = y, zm = z, pm = p;
    for (int it = 0; it < 200 && Q * fac >= fabs(A); it++) {
        double sx = sqrt(xm), sy = sqrt(ym), sz = sqrt(zm), sp = sqrt(pm);
        double lam = sx * sy + sx * sz + sy * sz;
        double dm = (sp + sx) * (sp + sy) * (sp + sz);
        double em = fac * fac * fac * delta / (dm * dm);
        sum += fac / dm * rc1(em);
        xm = 0.25 * (xm + lam); ym = 0.25 * (ym + lam); zm = 0.25 * (zm + lam); pm = 0.25 * (pm + lam);
        A = 0.25 * (A + lam);
        fac *= 0.25;
    }
    double X = (A0 - x) * fac / A, Y = (A0 - y) * fac / A, Z = (A0 - z) * fac / A;
    double P = -(X + Y + Z) / 2.0;
    double XYZ = X * Y * Z, P2 = P * P;
    double E2 = X * Y + X * Z + Y * Z - 3.0 * P2;
    double E3 = XYZ + 2.0 * E2 * P + 4.0 * P2 * P;
    double E4 = (2.0 * XYZ + E2 * P + 3.0 * P2 * P) * P;
    double E5 = XYZ * P2;
    return fac / (A * sqrt(A)) * (1.0 - 3.0 * E2 / 14.0 + E3 / 6.0 + 9.0 * E2 * E2 / 88.0 - 3.0 * E4 / 22.0
                                   - 9.0 * E2 * E3 / 52.0 + 3.0 * E5 / 26.0) + 6.0 * sum;
}

/* ∫_0^x κ / (1 + κ sqrt(1 - m sin²θ)) dθ, x in [0, π/2] (see geodesic._ell_H, _gl_H, _H_any) */
static double H_any(double x, double m, double m1, double kap, double aa, double bb)
{
    if (aa < 1e-4) {
        double hx = 0.5 * x, acc = 0.0;
        for (int k = 0; k < 32; k++) {
            double s = sin(hx * (1.0 + GLX32[k]));
            double h = kap / (1.0 + kap * sqrt(1.0 - m * s * s));
            acc = (k == 0) ? h * GLW32[0] : acc + h * GLW32[k];
        }
        return 0.5 * x * acc;
    }
    double sx = sin(x), cx = cos(x);
    double c2 = cx * cx, s2 = sx * sx;
    double d2 = c2 + m1 * s2;
    double rf = carlson_rf(c2, d2, 1.0);
    double rj = carlson_rj(c2, d2, 1.0, 1.0 + (bb / aa) * s2);
    double t1 = atan2(sqrt(aa + bb) * sx, sqrt(aa) * cx) / sqrt(aa * (aa + bb));
    return kap * t1 - (kap * kap / aa) * sx * rf + (bb / (3.0 * aa * aa)) * (s2 * sx) * rj;
}

static double H_full(double phi, double m, double m1, double kap, double aa, double bb, double Hhalf)
{
    double k = nround(phi / PI);
    double r = phi - k * PI;
    double full = k == 0 ? 0.0 : 2.0 * k * Hhalf;
    return full + nsign(r) * H_any(fabs(r), m, m1, kap, aa, bb);
}

/* ------------------------------------------------------------------------ */
/* elliptic solution: per-geodesic constants and evaluation                 */
/* ------------------------------------------------------------------------ */

typedef struct {
    double ident, sn0, cn0, dn0, phi0, ms, m1s, nu, kap, d, P, Q, aa, ka, kb, kc;
    double a0, a1, b0, b1, ex, ey, ez, B0w, B0x, B0y, B0z;
} ellc;

static inline quat bmin(double ex, double ey, double ez, double px, double py, double pz)
{
    double w = 1.0 + ex * px + ey * py + ez * pz;
    double bx = ey * pz - ez * py;
    double by = ez * px - ex * pz;
    double bz = ex * py - ey * px;
    double k = 1.0 / sqrt(2.0 * w);
    quat r = {w * k, bx * k, by * k, bz * k};
    return r;
}

#define SEL(k0, k1, x, y, z) ((k0) ? (x) : ((k1) ? (y) : (z)))

static void ell_setup(double ux, double uy, double uz, double I1, double I2, double I3, ellc *C)
{
    int h0 = (I1 >= I2) && (I1 >= I3);
    int h1 = !h0 && (I2 >= I3);
    int l0 = (I1 < I2) && (I1 < I3);
    int l1 = !l0 && (I2 < I3);
    double Ilo = SEL(l0, l1, I1, I2, I3);
    double Ihi = SEL(h0, h1, I1, I2, I3);
    double Ib = I1 + I2 + I3 - Ilo - Ihi;
    int b0 = !(h0 || l0), b1 = !(h1 || l1);
    double Wlo = SEL(l0, l1, ux, uy, uz);
    double Whi = SEL(h0, h1, ux, uy, uz);
    double Wb = SEL(b0, b1, ux, uy, uz);
    double Tlo = Ilo * Wlo * Wlo, Thi = Ihi * Whi * Whi, Tb = Ib * Wb * Wb;
    double twoE = Tlo + Tb + Thi;
    double G = sqrt(Ilo * Tlo + Ib * Tb + Ihi * Thi);
    double Db = Tlo * (Ilo - Ib) + Thi * (Ihi - Ib);
    int high = Db >= 0;
    double Ia = high ? Ilo : Ihi, Ic = high ? Ihi : Ilo;
    double Wa = high ? Wlo : Whi, Wc = high ? Whi : Wlo;
    double Ta = high ? Tlo : Thi, Tc = high ? Thi : Tlo;
    double dca = fabs(Ic - Ia), dcb = fabs(Ic - Ib), dba = fabs(Ib - Ia);
    double Dc = Ta * dca + Tb * dcb;
    double Da = Tb * dba + Tc * dca;
    int ident = G == 0;
    double Gs = ident ? 1.0 : G;
    double Das = ident ? 1.0 : Da;
    double m = nmin(dba * Dc / (dcb * Das), 1.0);
    double m1 = dca * fabs(Db) / (dcb * Das);
    double ms = ident ? 0.5 : m, m1s = ident ? 0.5 : m1;
    double s = Wc < 0 ? -1.0 : 1.0;
    int a0 = high ? l0 : h0, a1 = high ? l1 : h1;
    int c0 = high ? h0 : l0, c1 = high ? h1 : l1;
    int b2 = !(b0 || b1);
    double chi = ((a0 && b1) || (a1 && b2) || (b0 && !(a0 || a1))) ? 1.0 : -1.0;
    double sgn = (Ic > Ib ? chi : -chi) * s;
    double IaIbIc = Ia * Ib * Ic;
    double nu = sgn * sqrt(dcb * Da / IaIbIc);
    double sa = sqrt(Ia * dca), sb = sqrt(Ib * dcb), rDc = sqrt(Dc);
    double Aa = rDc / sa, Ab = rDc / sb, Ac = sqrt(Da / (Ic * dca));
    double X = Wa * sa, Y = Wb * sb;
    double phi0 = atan2(Y, X);
    double rho = sqrt(X * X + Y * Y);
    int rz = rho == 0;
    double rhos = rz ? 1.0 : rho;
    double cn0 = rz ? 1.0 : X / rhos;
    double sn0 = Y / rhos;
    double dn0 = sqrt(cn0 * cn0 + m1s * (sn0 * sn0));
    double kap = nmin(Ic * Ac / Gs, 1.0);
    double d = acosh(1.0 / sqrt(nmax(ms, 1e-300)));
    double iG = 1.0 / Gs;
    double ex = c0 ? s : 0.0, ey = c1 ? s : 0.0, ez = (c0 || c1) ? 0.0 : s;
    quat B0 = bmin(ex, ey, ez, I1 * ux * iG, I2 * uy * iG, I3 * uz * iG);
    C->ident = ident; C->sn0 = sn0; C->cn0 = cn0; C->dn0 = dn0; C->phi0 = phi0;
    C->ms = ms; C->m1s = m1s; C->nu = nu; C->kap = kap; C->d = d;
    C->P = twoE / Gs; C->Q = (twoE - Gs * Gs / Ic) / Gs;
    C->aa = Ia * Dc / (Gs * Gs * dca);
    C->ka = Ia * Aa * iG; C->kb = Ib * Ab * iG; C->kc = s * Ic * Ac * iG;
    C->a0 = a0; C->a1 = a1; C->b0 = b0; C->b1 = b1;
    C->ex = ex; C->ey = ey; C->ez = ez;
    C->B0w = B0.w; C->B0x = B0.x; C->B0y = B0.y; C->B0z = B0.z;
}

/* point at time t (has_t) or 1; with pre != NULL: pre ⊗ Rot(n, ψ) ⊗ B(M(t))ᵀ (pre where G = 0) */
static quat ell_eval(const ellc *C, int has_t, double t, const quat *pre)
{
    double ms = C->ms, m1s = C->m1s, kap = C->kap, d = C->d;
    double nu = has_t ? C->nu * t : C->nu;
    double jper = 0.0, nur = nu, nsub = 1.0;
    double snv, cnv, dnv;
    if (fabs(nu) >= 0.5 * PI) {
        double Kq = ellipkm1(m1s);
        double jj = nround(nu / (2.0 * Kq));
        jper = jj;
        nur = jj == 0 ? nu : nu - jj * (2.0 * Kq);
        nsub = nmax(ceil(fabs(nur) * 0.4), 1.0);
        if (!(nsub <= 1e7)) { quat bad = {NAN, NAN, NAN, NAN}; return bad; }   /* the caller falls back */
        sncndn(nur / nsub, ms, &snv, &cnv, &dnv);
    } else {
        sncndn(nu, ms, &snv, &cnv, &dnv);
    }
    double sn1 = C->sn0, cn1 = C->cn0, dn1 = C->dn0, dphi;
    add_step(&sn1, &cn1, &dn1, &dphi, snv, cnv, dnv, ms, m1s);
    for (int k = 1; k < (int)nsub; k++) {
        double dp;
        add_step(&sn1, &cn1, &dn1, &dp, snv, cnv, dnv, ms, m1s);
        dphi = dphi + dp;
    }
    int wrap = jper != 0;
    if (wrap) {
        double sg = fmod(jper, 2.0) == 0 ? 1.0 : -1.0;
        sn1 *= sg;
        cn1 *= sg;
    }
    double phi0 = C->phi0;
    double phi1 = phi0 + dphi + jper * PI;
    double cen = phi0 + 0.5 * dphi;
    double L = nmax(0.5 * fabs(dphi), 1e-30);
    double x = (0.5 * PI + PI * nround((cen - 0.5 * PI) / PI) - cen) / L;
    double y = d / L;
    double y2 = y * y;
    double ea = 0.5 * (sqrt((x + 1.0) * (x + 1.0) + y2) + sqrt((x - 1.0) * (x - 1.0) + y2));
    double lrho = log(ea + sqrt(ea * ea - 1.0));
    int ident = C->ident != 0;
    int near_ = !ident;
    double Jint = 0.0;
    int fast = 0;
    if (wrap) {
        int fullok = 0;
        static const int NT[3] = {16, 32, 64};
        static const double *TT[3] = {TRAP16, TRAP32, TRAP64};
        double lo_ = INFINITY;
        for (int i = 0; i < 3; i++) {
            double thr = 18.0 / NT[i];
            int sel = (d > thr) && (d <= lo_);
            lo_ = thr;
            if (!sel) continue;
            double acc = 0.0;
            for (int k = 0; k < NT[i]; k++) {
                double s2 = TT[i][k];
                acc += 1.0 / (1.0 + kap * sqrt((1.0 - s2) + m1s * s2));
            }
            Jint = jper * (PI / NT[i]) * kap * acc;
            fullok = 1;
        }
        near_ = near_ && fullok;
    }
    {
        static const int NG[4] = {6, 10, 20, 40};
        static const double *GX[4] = {GLX6, GLX10, GLX20, GLX40};
        static const double *GW[4] = {GLW6, GLW10, GLW20, GLW40};
        double lo_ = INFINITY;
        for (int i = 0; i < 4; i++) {
            int N = NG[i];
            double thr = 36.0 / (2 * N);
            int sel = near_ && (lrho > thr) && (lrho <= lo_);
            lo_ = thr;
            if (!sel) continue;
            fast = 1;
            double hd = 0.5 * dphi;
            double acc = 0.0;
            double sc = sin(cen), cc = cos(cen);
            for (int k = 0; k < N / 2; k++) {
                double xx = hd * GX[i][N - 1 - k];
                double sx = sin(xx), cx = cos(xx);
                double a1 = sc * cx, a2 = cc * sx;
                double sth = a1 + a2, s2 = sth * sth;
                acc += GW[i][k] / (1.0 + kap * sqrt((1.0 - s2) + m1s * s2));
                sth = a1 - a2; s2 = sth * sth;
                acc += GW[i][k] / (1.0 + kap * sqrt((1.0 - s2) + m1s * s2));
            }
            Jint += (hd * kap) * acc;
        }
    }
    if (!fast && !ident) {
        double bb = kap * kap * ms;
        double Hhalf = H_any(0.5 * PI, ms, m1s, kap, C->aa, bb);
        Jint = H_full(phi1, ms, m1s, kap, C->aa, bb, Hhalf) - H_full(phi0, ms, m1s, kap, C->aa, bb, Hhalf);
    }
    double nus = C->nu == 0 ? 1.0 : C->nu;
    double psi = has_t ? C->P * t - C->Q * Jint / nus : C->P - C->Q * Jint / nus;
    double Ma = C->ka * cn1, Mb = C->kb * sn1, Mc = C->kc * dn1;
    int a0 = C->a0 != 0, a1 = C->a1 != 0, b0 = C->b0 != 0, b1 = C->b1 != 0;
    double m1x = a0 ? Ma : (b0 ? Mb : Mc);
    double m1y = a1 ? Ma : (b1 ? Mb : Mc);
    double m1z = (a0 || a1) ? ((b0 || b1) ? Mc : Mb) : Ma;
    quat B1 = bmin(C->ex, C->ey, C->ez, m1x, m1y, m1z);
    double ch = cos(0.5 * psi), shh = sin(0.5 * psi);
    quat Z = {ch, shh * C->ex, shh * C->ey, shh * C->ez};
    if (pre == NULL) {
        if (ident) { quat one = {1.0, 0.0, 0.0, 0.0}; return one; }
        quat B0 = {C->B0w, C->B0x, C->B0y, C->B0z};
        return qmul(qmul(B0, Z), qconj(B1));
    }
    if (ident) return *pre;
    return qmul(qmul(*pre, Z), qconj(B1));
}

/* symmetric-axis index as geodesic._exp_id_block: -1 if three distinct inertias */
static inline int sym_axis(double I1, double I2, double I3)
{
    int e12 = I1 == I2, e13 = I1 == I3, e23 = I2 == I3;
    if (!(e12 || e13 || e23)) return -1;
    return e23 ? 0 : (e13 ? 1 : 2);
}

/* end point at time 1 from the identity; returns 0 where not finite */
static inline int exp_id(double ux, double uy, double uz, double I1, double I2, double I3, quat *q)
{
    int c = sym_axis(I1, I2, I3);
    if (c >= 0) {
        *q = exp_sym(ux, uy, uz, I1, I2, I3, c);
    } else {
        ellc C;
        ell_setup(ux, uy, uz, I1, I2, I3, &C);
        *q = ell_eval(&C, 0, 1.0, NULL);
    }
    return finite4(&q->w);
}

/* ------------------------------------------------------------------------ */
/* log from the identity: series start and damped Newton (geodesic._newton)  */
/* ------------------------------------------------------------------------ */

#define CARRY 0.02
#define FIRST_ITER 8
#define FAR 0.3
#define SERIES_NEWTON_ITER 6
#define SERIES_NEWTON_MAX 0.5
#define STAGE_TOL 1e-3
#define STAGE_ITER 4

static inline void rot_inv(quat q, const double *v, double *o)
{
    double x = q.x, y = q.y, z = q.z, w = q.w;
    double vx = v[0], vy = v[1], vz = v[2];
    double tx = 2.0 * (-y * vz + z * vy);
    double ty = 2.0 * (-z * vx + x * vz);
    double tz = 2.0 * (-x * vy + y * vx);
    o[0] = vx + w * tx + (-y * tz + z * ty);
    o[1] = vy + w * ty + (-z * tx + x * tz);
    o[2] = vz + w * tz + (-x * ty + y * tx);
}

static void inv3(const double *J, double *o)
{
    double a = J[0], b = J[1], c = J[2], d = J[3], e = J[4], f = J[5], g = J[6], h = J[7], i = J[8];
    double A = e * i - f * h, B = f * g - d * i, C = d * h - e * g;
    double det = a * A + b * B + c * C;
    double k = 1.0 / (det == 0 ? 1e-300 : det);
    o[0] = A * k; o[1] = (c * h - b * i) * k; o[2] = (b * f - c * e) * k;
    o[3] = B * k; o[4] = (a * i - c * g) * k; o[5] = (c * d - a * f) * k;
    o[6] = C * k; o[7] = (b * g - a * h) * k; o[8] = (a * e - b * d) * k;
}

static void mat3(const double *A, const double *B, double *o)
{
    for (int i = 0; i < 3; i++)
        for (int j = 0; j < 3; j++)
            o[3 * i + j] = A[3 * i] * B[j] + A[3 * i + 1] * B[3 + j] + A[3 * i + 2] * B[6 + j];
}

static inline double energy3(const double *u, const double *I)
{
    return 0.5 * (I[0] * u[0] * u[0] + I[1] * u[1] * u[1] + I[2] * u[2] * u[2]);
}

/* residual F = Log(q⁻¹ r) at u; returns 0 if exp is not finite */
static inline int eval_u(const double *u, const double *I, quat r, quat *q, double *F)
{
    if (!exp_id(u[0], u[1], u[2], I[0], I[1], I[2], q)) return 0;
    qlog3(qmul(qconj(*q), r), F);
    return 1;
}

/* Newton step matrix K and J_E (geodesic._step_matrix); returns 0 on a non-finite exp */
static int step_matrix(const double *u, const double *I, quat q, const double *JEold, int have,
                       const double *SY, double *K, double *JE)
{
    double I1 = I[0], I2 = I[1], I3 = I[2];
    double ux = u[0], uy = u[1], uz = u[2];
    double mv[3] = {I1 * ux, I2 * uy, I3 * uz};
    double mx = mv[0], my = mv[1], mz = mv[2];
    double M1[3], uq[3];
    rot_inv(q, mv, M1);
    double W1[3] = {M1[0] / I1, M1[1] / I2, M1[2] / I3};
    double d2[3] = {(my * uz - mz * uy) / I1, (mz * ux - mx * uz) / I2, (mx * uy - my * ux) / I3};
    rot_inv(q, u, uq);
    double x2[3] = {W1[0] - uq[0], W1[1] - uq[1], W1[2] - uq[2]};
    double d3[3] = {uy * d2[2] - uz * d2[1], uz * d2[0] - ux * d2[2], ux * d2[1] - uy * d2[0]};
    double nu_ = norm3(u), n2 = norm3(d2), n3 = norm3(d3);
    int good = (n3 > 1e-3 * nu_ * n2) && (nu_ > 1e-6);
    quat qc = qconj(q);
    double hs = 1e-7 * nmax(1.0, nu_);
    if (good) {
        double e3[3] = {d3[0] / n3, d3[1] / n3, d3[2] / n3};
        double x3[3];
        if (have) {
            const double *Jo = JEold;
            for (int k = 0; k < 3; k++)
                x3[k] = Jo[3 * k] * e3[0] + Jo[3 * k + 1] * e3[1] + Jo[3 * k + 2] * e3[2];
            const double *s_ = SY, *y_ = SY + 3;
            double es = e3[0] * s_[0] + e3[1] * s_[1] + e3[2] * s_[2];
            int ok_ = fabs(es) > 0.2 * norm3(s_);
            double inv = ok_ ? 1.0 / es : 0.0;
            for (int k = 0; k < 3; k++) {
                double Js = Jo[3 * k] * s_[0] + Jo[3 * k + 1] * s_[1] + Jo[3 * k + 2] * s_[2];
                x3[k] += (y_[k] - Js) * inv;
            }
        } else {
            double h = hs;
            quat qp;
            if (!exp_id(ux + h * e3[0], uy + h * e3[1], uz + h * e3[2], I1, I2, I3, &qp)) return 0;
            double xf[3];
            qlog3(qmul(qc, qp), xf);
            for (int k = 0; k < 3; k++) x3[k] = xf[k] / h;
        }
        double Xi[9] = {W1[0], x2[0], x3[0], W1[1], x2[1], x3[1], W1[2], x2[2], x3[2]};
        double De[9] = {ux, d2[0], e3[0], uy, d2[1], e3[1], uz, d2[2], e3[2]};
        double iXi[9], iDe[9];
        inv3(Xi, iXi);
        inv3(De, iDe);
        mat3(De, iXi, K);
        mat3(Xi, iDe, JE);
    } else {
        double cols[3][3];
        for (int c = 0; c < 3; c++) {
            double up[3] = {ux, uy, uz};
            up[c] = up[c] + hs;
            quat qp;
            if (!exp_id(up[0], up[1], up[2], I1, I2, I3, &qp)) return 0;
            double xf[3];
            qlog3(qmul(qc, qp), xf);
            for (int k = 0; k < 3; k++) cols[c][k] = xf[k] / hs;
        }
        double Xi[9] = {cols[0][0], cols[1][0], cols[2][0], cols[0][1], cols[1][1], cols[2][1],
                        cols[0][2], cols[1][2], cols[2][2]};
        inv3(Xi, K);
        memcpy(JE, Xi, sizeof Xi);
    }
    return 1;
}

/* damped Newton on one element (geodesic._newton, no state); returns 0 on a non-finite exp */
static int newton(quat r, const double *I, double *u, double tol, int max_iter, double *rn_out)
{
    quat q;
    double res[3];
    if (!eval_u(u, I, r, &q, res)) return 0;
    double rn = norm3(res);
    double JE[9] = {0}, SY[6] = {0};
    int have = 0;
    int act = rn > tol;
    for (int it = 0; it < max_iter && act; it++) {
        double K[9], JEn[9];
        if (!step_matrix(u, I, q, JE, have, SY, K, JEn)) return 0;
        memcpy(JE, JEn, sizeof JE);
        double d[3];
        for (int i = 0; i < 3; i++) d[i] = K[3 * i] * res[0] + K[3 * i + 1] * res[1] + K[3 * i + 2] * res[2];
        double dn = norm3(d);
        double sc = dn > 1.0 ? 1.0 / nmax(dn, 1e-300) : 1.0;
        for (int i = 0; i < 3; i++) d[i] = d[i] * sc;
        double lam = 1.0;
        double newu[3] = {u[0], u[1], u[2]}, newf[3] = {res[0], res[1], res[2]};
        quat newq = q;
        double newrn = rn;
        int moved = 0;
        for (int ls = 0; ls < 6; ls++) {
            double cand[3] = {u[0] + lam * d[0], u[1] + lam * d[1], u[2] + lam * d[2]};
            quat qc;
            double fc[3];
            if (!eval_u(cand, I, r, &qc, fc)) return 0;
            double rc = norm3(fc);
            if (rc < rn && isfinite(rc)) {
                memcpy(newu, cand, sizeof cand);
                memcpy(newf, fc, sizeof fc);
                newq = qc;
                newrn = rc;
                moved = 1;
                break;
            }
            lam *= 0.25;
        }
        double yv[3];
        qlog3(qmul(qconj(q), newq), yv);
        for (int k = 0; k < 3; k++) {
            SY[k] = newu[k] - u[k];
            SY[3 + k] = yv[k];
            u[k] = newu[k];
            res[k] = newf[k];
        }
        q = newq;
        rn = newrn;
        int retry = !moved && have;
        have = moved && (norm3(SY) <= CARRY * nmax(norm3(newu), 0.1));
        act = (moved || retry) && (newrn > tol);
    }
    *rn_out = rn;
    return 1;
}

static inline void series_corr(const double *u, const double *I, double *o)
{
    double I1 = I[0], I2 = I[1], I3 = I[2];
    double ux = u[0], uy = u[1], uz = u[2];
    double mx = I1 * ux, my = I2 * uy, mz = I3 * uz;
    double ax = (my * uz - mz * uy) / I1;
    double ay = (mz * ux - mx * uz) / I2;
    double az = (mx * uy - my * ux) / I3;
    double nx = I1 * ax, ny = I2 * ay, nz = I3 * az;
    double bx = (ny * uz - nz * uy + my * az - mz * ay) / I1;
    double by = (nz * ux - nx * uz + mz * ax - mx * az) / I2;
    double bz = (nx * uy - ny * ux + mx * ay - my * ax) / I3;
    double cx = uy * az - uz * ay;
    double cy = uz * ax - ux * az;
    double cz = ux * ay - uy * ax;
    o[0] = 0.5 * ax + bx / 6.0 + cx / 12.0;
    o[1] = 0.5 * ay + by / 6.0 + cy / 12.0;
    o[2] = 0.5 * az + bz / 6.0 + cz / 12.0;
}

static void series_newton(const double *w, const double *I, int iters, double *uf)
{
    double wn = norm3(w);
    uf[0] = w[0]; uf[1] = w[1]; uf[2] = w[2];
    for (int it = 0; it < iters; it++) {
        double u[3] = {uf[0], uf[1], uf[2]}, f[3], F[3];
        series_corr(u, I, f);
        for (int k = 0; k < 3; k++) F[k] = u[k] + f[k] - w[k];
        if (norm3(F) <= 1e-10 * wn) break;
        double h = 1e-6 * nmax(norm3(u), 1e-3);
        double ih = 1.0 / h;
        double cols[3][3];
        for (int c = 0; c < 3; c++) {
            double up[3] = {u[0], u[1], u[2]}, fp[3];
            up[c] = u[c] + h;
            series_corr(up, I, fp);
            for (int k = 0; k < 3; k++) cols[c][k] = (fp[k] - f[k]) * ih + (k == c ? 1.0 : 0.0);
        }
        double J[9] = {cols[0][0], cols[1][0], cols[2][0], cols[0][1], cols[1][1], cols[2][1],
                       cols[0][2], cols[1][2], cols[2][2]};
        double Kk[9];
        inv3(J, Kk);
        for (int i = 0; i < 3; i++)
            uf[i] = u[i] - (Kk[3 * i] * F[0] + Kk[3 * i + 1] * F[1] + Kk[3 * i + 2] * F[2]);
    }
}

static void series_start(const double *w, const double *I, double *out, int *gn)
{
    double u[3] = {w[0], w[1], w[2]}, prev[3], c[3] = {0, 0, 0};
    for (int it = 0; it < 3; it++) {
        memcpy(prev, u, sizeof u);
        series_corr(u, I, c);
        for (int k = 0; k < 3; k++) u[k] = w[k] - c[k];
    }
    double c2 = norm3(c);
    double dm[3] = {u[0] - prev[0], u[1] - prev[1], u[2] - prev[2]};
    double moved = norm3(dm);
    double wn = norm3(w);
    int safe = (c2 <= 0.3 * wn) && (moved <= 0.1 * c2 + 1e-300);
    *gn = 0;
    for (int k = 0; k < 3; k++) out[k] = safe ? u[k] : w[k];
    if (!safe && wn > 0) {
        double uj[3], fj[3], dj[3], rj3[3];
        series_newton(w, I, SERIES_NEWTON_ITER, uj);
        for (int k = 0; k < 3; k++) dj[k] = uj[k] - w[k];
        double cj = norm3(dj);
        series_corr(uj, I, fj);
        for (int k = 0; k < 3; k++) rj3[k] = uj[k] + fj[k] - w[k];
        double rj = norm3(rj3);
        if (isfinite(rj) && (rj <= 1e-8 * wn) && (cj <= SERIES_NEWTON_MAX * wn)) {
            for (int k = 0; k < 3; k++) out[k] = uj[k];
            *gn = 1;
        }
    }
}

/* continuation in the target (geodesic._cont_target) from u = 0: exp_id(u) = Exp(s w), s = k/K */
static int cont_target(quat r, const double *w, const double *I, int K, double tol, int max_iter,
                       double *u, double *rn)
{
    u[0] = u[1] = u[2] = 0.0;
    for (int k = 1; k <= K; k++) {
        double s = (double)k / (double)K;
        quat rs = k == K ? r : qexp3(s * w[0], s * w[1], s * w[2]);
        if (!newton(rs, I, u, k == K ? tol : STAGE_TOL, k == K ? max_iter : STAGE_ITER, rn)) return 0;
    }
    return 1;
}

/* continuation in the metric (geodesic._cont_metric) from the bi-invariant one: I(s) = I^s */
static int cont_metric(quat r, const double *w, const double *I, int K, double tol, int max_iter,
                       double *u, double *rn)
{
    double L[3] = {log(I[0]), log(I[1]), log(I[2])};
    memcpy(u, w, 3 * sizeof(double));
    for (int k = 1; k <= K; k++) {
        double s = (double)k / (double)K;
        double Is[3] = {exp(s * L[0]), exp(s * L[1]), exp(s * L[2])};
        if (!newton(r, Is, u, k == K ? tol : STAGE_TOL, k == K ? max_iter : STAGE_ITER, rn)) return 0;
    }
    return 1;
}

/* geodesic._RESTARTS (0.7 * numpy.random.default_rng(20261213).normal(size=(8, 3))) */
static const double RESTARTS[8][3] = {
    {0.3485495665931821, 0.04580957330500433, -1.086915836555327},
    {2.0491956668092492, 0.2956245432899199, -0.6682054477843351},
    {1.2137496064611102, -0.4384714918564209, 1.3651970865572256},
    {-0.6786879179008736, 0.28285455968935475, 0.20771958565058704},
    {0.9359680038896424, -0.3449840627900583, -0.7644517496822497},
    {0.6880350110980076, -0.5189242120267029, 0.41835919926565046},
    {-0.8234034865435885, 0.4699930461545812, 0.1575725240215944},
    {-0.6634365315357728, 0.32811767169038053, 0.1842517243308899}};

/* geodesic._log_id for one element: the same candidates in the same order
   (series start, Newton from Log r where that start is suspect, continuation
   in the target, in the metric, the long way round, fixed restarts), the
   converged one of least energy wins; 1 = accepted (u set, converged to tol).
   Not accepted (0): a non-finite exp on the way, or no candidate converged:
   the caller runs the NumPy _log_id (which then reports ok = False with its
   best-effort velocity). */
/* candidate uc with residual rnc (geodesic._log_id's consider): the converged one of least energy wins */
static inline void consider(const double *uc, double rnc, const double *I, double tol,
                            double *u, double *E, double *rn, int *ok)
{
    int okc = rnc <= tol;
    double Ec = okc ? energy3(uc, I) : INFINITY;
    if (okc && Ec < *E * (1.0 - 1e-9)) { memcpy(u, uc, 3 * sizeof(double)); *E = Ec; }
    if (!*ok && !okc && rnc < *rn) { memcpy(u, uc, 3 * sizeof(double)); *rn = rnc; }
    if (okc) *ok = 1;
}

static int log_id_one(quat r, const double *I, double tol, int max_iter, double *u)
{
    double w0[3];
    qlog3(r, w0);
    double th = norm3(w0);
    double Ebound = energy3(w0, I) * (1.0 + 1e-9);
    int it1 = max_iter < FIRST_ITER ? max_iter : FIRST_ITER;
    double g0[3];
    int gn;
    series_start(w0, I, g0, &gn);
    memcpy(u, g0, sizeof g0);
    double rn;
    /* 0. Newton from the series start */
    if (!newton(r, I, u, tol, it1, &rn)) return 0;
    int ok = rn <= tol;
    double E = ok ? energy3(u, I) : INFINITY;
    int suspect = 0;
    if (gn) {
        double dd[3] = {u[0] - g0[0], u[1] - g0[1], u[2] - g0[2]};
        if (!ok || norm3(dd) > FAR * th) {
            /* the Newton-inverted series start failed or ended far from it: also Newton from Log r */
            double uc[3] = {w0[0], w0[1], w0[2]}, rnc;
            if (!newton(r, I, uc, tol, it1, &rnc)) return 0;
            int okc = rnc <= tol;
            double Ec = okc ? energy3(uc, I) : INFINITY;
            if ((okc && Ec < E * (1.0 - 1e-9)) || (!ok && !okc && rnc < rn)) {
                memcpy(u, uc, sizeof uc);
                E = Ec; rn = rnc; ok = okc;
            }
            if (!okc) suspect = 1;
        }
    }
    double uc[3], rnc;
    /* 1. continuation in the target (8, then 32 stages) */
    if (!ok || E > Ebound || suspect) {
        static const int TK[2] = {8, 32};
        for (int i = 0; i < 2; i++) {
            if (!cont_target(r, w0, I, TK[i], tol, max_iter, uc, &rnc)) return 0;
            consider(uc, rnc, I, tol, u, &E, &rn, &ok);
            if (!(!ok || E > Ebound)) break;
        }
    }
    /* 2. continuation in the metric (4 stages) */
    if (!ok) {
        if (!cont_metric(r, w0, I, 4, tol, max_iter, uc, &rnc)) return 0;
        consider(uc, rnc, I, tol, u, &E, &rn, &ok);
    }
    /* 3. the long way round for angles > 90° */
    if (th > 0.5 * PI) {
        double f = (th - 2.0 * PI) / th;
        double wl[3] = {w0[0] * f, w0[1] * f, w0[2] * f};
        memcpy(uc, wl, sizeof wl);
        if (!newton(r, I, uc, tol, max_iter, &rnc)) return 0;
        consider(uc, rnc, I, tol, u, &E, &rn, &ok);
        if (!ok) {
            if (!cont_target(r, wl, I, 16, tol, max_iter, uc, &rnc)) return 0;
            consider(uc, rnc, I, tol, u, &E, &rn, &ok);
        }
    }
    /* 4. fixed restarts around Log r, the first success wins */
    for (int i = 0; i < 8 && !ok; i++) {
        double scale = nmax(th, 0.3);
        uc[0] = w0[0] + scale * RESTARTS[i][0];
        uc[1] = w0[1] + scale * RESTARTS[i][1];
        uc[2] = w0[2] + scale * RESTARTS[i][2];
        if (!newton(r, I, uc, tol, max_iter < 15 ? max_iter : 15, &rnc)) return 0;
        consider(uc, rnc, I, tol, u, &E, &rn, &ok);
    }
    if (!ok) return 0;
    return isfinite(u[0]) && isfinite(u[1]) && isfinite(u[2]);
}

/* ------------------------------------------------------------------------ */
/* argument handling                                                        */
/* ------------------------------------------------------------------------ */

typedef struct {
    Py_buffer buf;
    int held;
    const double *p;
    Py_ssize_t step;      /* elements per item: width or 0 (broadcast) */
    double val[4];
} farg;

typedef struct {
    Py_buffer buf;
    int held;
    const char *p;
    Py_ssize_t step;      /* bytes per item or 0 */
    int size;             /* itemsize */
    int sgn;              /* signed */
    long val;
} iarg;

static void frel(farg *a) { if (a->held) { PyBuffer_Release(&a->buf); a->held = 0; } }
static void irel(iarg *a) { if (a->held) { PyBuffer_Release(&a->buf); a->held = 0; } }

static int fmt_is(const char *f, const char *chars)
{
    if (f == NULL) return strchr(chars, 'B') != NULL;
    if (*f == '<' || *f == '=' || *f == '@' || *f == '|') f++;
    return f[0] != 0 && f[1] == 0 && strchr(chars, f[0]) != NULL;
}

/* float64 array of n*width (step width) or width (step 0) values, or a Python number (width 1) */
static int get_f(PyObject *o, Py_ssize_t n, Py_ssize_t width, farg *a, const char *name)
{
    a->held = 0;
    if (width == 1 && (PyFloat_Check(o) || PyLong_Check(o))) {
        a->val[0] = PyFloat_AsDouble(o);
        if (a->val[0] == -1.0 && PyErr_Occurred()) return -1;
        a->p = a->val;
        a->step = 0;
        return 0;
    }
    if (PyObject_GetBuffer(o, &a->buf, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return -1;
    a->held = 1;
    if (a->buf.itemsize != 8 || !fmt_is(a->buf.format, "d")) {
        PyErr_Format(PyExc_TypeError, "%s: float64 buffer expected", name);
        frel(a);
        return -1;
    }
    Py_ssize_t len = a->buf.len / 8;
    a->p = (const double *)a->buf.buf;
    if (len == n * width) a->step = width;
    else if (len == width) a->step = 0;
    else {
        PyErr_Format(PyExc_ValueError, "%s: %zd values for %zd elements", name, len, n);
        frel(a);
        return -1;
    }
    return 0;
}

static int get_w(PyObject *o, Py_ssize_t nbytes, Py_buffer *b, const char *name)
{
    if (PyObject_GetBuffer(o, b, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) return -1;
    if (b->len != nbytes) {
        PyErr_Format(PyExc_ValueError, "%s: output buffer of %zd bytes, %zd expected", name, b->len, nbytes);
        PyBuffer_Release(b);
        return -1;
    }
    return 0;
}

/* integer/bool array of n (or 1) values, or a Python int */
static int get_i(PyObject *o, Py_ssize_t n, iarg *a, const char *name)
{
    a->held = 0;
    if (PyLong_Check(o)) {
        a->val = PyLong_AsLong(o);
        if (a->val == -1 && PyErr_Occurred()) return -1;
        a->p = (const char *)&a->val;
        a->step = 0;
        a->size = sizeof(long);
        a->sgn = 1;
        return 0;
    }
    if (PyObject_GetBuffer(o, &a->buf, PyBUF_C_CONTIGUOUS | PyBUF_FORMAT) < 0) return -1;
    a->held = 1;
    a->size = (int)a->buf.itemsize;
    const char *f = a->buf.format;
    if (fmt_is(f, "?BHILQN")) a->sgn = 0;
    else if (fmt_is(f, "bhilqn")) a->sgn = 1;
    else a->size = 0;
    if (a->size != 1 && a->size != 2 && a->size != 4 && a->size != 8) {
        PyErr_Format(PyExc_TypeError, "%s: integer or bool buffer expected", name);
        irel(a);
        return -1;
    }
    Py_ssize_t len = a->buf.len / a->size;
    a->p = (const char *)a->buf.buf;
    if (len == n) a->step = a->size;
    else if (len == 1) a->step = 0;
    else {
        PyErr_Format(PyExc_ValueError, "%s: %zd values for %zd elements", name, len, n);
        irel(a);
        return -1;
    }
    return 0;
}

static inline int64_t iget(const iarg *a, Py_ssize_t i)
{
    const char *p = a->p + a->step * i;
    switch (a->size) {
    case 1: return a->sgn ? (int64_t)*(const int8_t *)p : (int64_t)*(const uint8_t *)p;
    case 2: return a->sgn ? (int64_t)*(const int16_t *)p : (int64_t)*(const uint16_t *)p;
    case 4: return a->sgn ? (int64_t)*(const int32_t *)p : (int64_t)*(const uint32_t *)p;
    default:
        if (a->sgn) return *(const int64_t *)p;
        { uint64_t v = *(const uint64_t *)p; return v > (uint64_t)INT64_MAX ? -1 : (int64_t)v; }
    }
}

/* validation of the inputs, as geodesic._unit / _float_array / _metric / _side_array */
static int check_quats(const farg *a, Py_ssize_t n)
{
    Py_ssize_t m = a->step ? n : 1;
    for (Py_ssize_t i = 0; i < m; i++) {
        const double *q = a->p + 4 * i;
        if (!finite4(q)) return 1;
    }
    for (Py_ssize_t i = 0; i < m; i++) {
        const double *q = a->p + 4 * i;
        double nn = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
        if (fabs(nn - 1.0) > 1e-6) return 2;
    }
    return 0;
}

static int check_finite(const farg *a, Py_ssize_t n, Py_ssize_t width)
{
    Py_ssize_t m = (a->step ? n : 1) * width;
    for (Py_ssize_t i = 0; i < m; i++)
        if (!isfinite(a->p[i])) return 1;
    return 0;
}

static int check_metric(const farg *b, const farg *g, Py_ssize_t n)
{
    if (check_finite(b, n, 1) || check_finite(g, n, 1)) return 1;
    Py_ssize_t mb = b->step ? n : 1, mg = g->step ? n : 1;
    for (Py_ssize_t i = 0; i < mb; i++) if (!(b->p[i] > 0)) return 3;
    for (Py_ssize_t i = 0; i < mg; i++) if (!(g->p[i] > 0)) return 3;
    return 0;
}

static int check_side(const iarg *s, Py_ssize_t n)
{
    Py_ssize_t m = s->step ? n : 1;
    for (Py_ssize_t i = 0; i < m; i++) {
        int64_t v = iget(s, i);
        if (v != 0 && v != 1) return 4;
    }
    return 0;
}

/* unit quaternion i, normalised as geodesic._unit (q / |q|; |q| = 1 leaves q unchanged) */
static inline quat get_quat(const farg *a, Py_ssize_t i, int normalize)
{
    const double *q = a->p + a->step * i;
    quat r = {q[0], q[1], q[2], q[3]};
    if (normalize) {
        double nn = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
        r.w = q[0] / nn; r.x = q[1] / nn; r.y = q[2] / nn; r.z = q[3] / nn;
    }
    return r;
}

/* ------------------------------------------------------------------------ */
/* exp(p, t v) with composition (geodesic._exp_flat)                        */
/* ------------------------------------------------------------------------ */

static PyObject *ck_exp(PyObject *self, PyObject *args)
{
    PyObject *oP, *oV, *oB, *oG, *oS, *oT, *oOut, *oBad;
    int normalize;
    if (!PyArg_ParseTuple(args, "OOOOOOpOO", &oP, &oV, &oB, &oG, &oS, &oT, &normalize, &oOut, &oBad))
        return NULL;
    farg P = {0}, V = {0}, B = {0}, G = {0}, T = {0};
    iarg S = {0};
    Py_buffer out, bad;
    int hout = 0, hbad = 0;
    PyObject *ret = NULL;
    if (PyObject_GetBuffer(oP, &P.buf, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    Py_ssize_t n = P.buf.len / 32;
    PyBuffer_Release(&P.buf);
    int hasT = oT != Py_None;
    if (get_f(oP, n, 4, &P, "P") || get_f(oV, n, 3, &V, "V") || get_f(oB, n, 1, &B, "B")
        || get_f(oG, n, 1, &G, "G") || get_i(oS, n, &S, "S") || (hasT && get_f(oT, n, 1, &T, "T")))
        goto done;
    if (get_w(oOut, n * 32, &out, "OUT")) goto done;
    hout = 1;
    if (get_w(oBad, n, &bad, "BAD")) goto done;
    hbad = 1;
    int code = check_quats(&P, n);
    if (!code) code = check_finite(&V, n, 3);
    if (!code && hasT) code = check_finite(&T, n, 1);
    if (!code) code = check_metric(&B, &G, n);
    if (!code) code = check_side(&S, n);
    Py_ssize_t nbad = 0;
    if (!code) {
        double *o = (double *)out.buf;
        char *bd = (char *)bad.buf;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < n; i++) {
            double sg = iget(&S, i) ? -1.0 : 1.0;
            double f = hasT ? sg * T.p[T.step * i] : sg;
            const double *v = V.p + V.step * i;
            quat e;
            int fin = exp_id(f * v[0], f * v[1], f * v[2], 1.0, B.p[B.step * i], G.p[G.step * i], &e);
            quat p = get_quat(&P, i, normalize);
            double spw = sg * p.w;
            o[4 * i + 0] = p.w * e.w - sg * (p.x * e.x + p.y * e.y + p.z * e.z);
            o[4 * i + 1] = spw * e.x + e.w * p.x + (p.y * e.z - p.z * e.y);
            o[4 * i + 2] = spw * e.y + e.w * p.y + (p.z * e.x - p.x * e.z);
            o[4 * i + 3] = spw * e.z + e.w * p.z + (p.x * e.y - p.y * e.x);
            bd[i] = !fin;
            nbad += !fin;
        }
        Py_END_ALLOW_THREADS
    }
    ret = Py_BuildValue("in", code, nbad);
done:
    frel(&P); frel(&V); frel(&B); frel(&G); frel(&T); irel(&S);
    if (hout) PyBuffer_Release(&out);
    if (hbad) PyBuffer_Release(&bad);
    return ret;
}

/* ------------------------------------------------------------------------ */
/* log (geodesic._log_flat, common path of _log_id)                         */
/* ------------------------------------------------------------------------ */

static PyObject *ck_log(PyObject *self, PyObject *args)
{
    PyObject *oP, *oQ, *oB, *oG, *oS, *oV, *oSt;
    double tol;
    int max_iter, normalize;
    if (!PyArg_ParseTuple(args, "OOOOOdipOO", &oP, &oQ, &oB, &oG, &oS, &tol, &max_iter, &normalize, &oV, &oSt))
        return NULL;
    farg P = {0}, Q = {0}, B = {0}, G = {0};
    iarg S = {0};
    Py_buffer vb, st;
    int hv = 0, hst = 0;
    PyObject *ret = NULL;
    if (PyObject_GetBuffer(oP, &P.buf, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    Py_ssize_t n = P.buf.len / 32;
    PyBuffer_Release(&P.buf);
    if (get_f(oP, n, 4, &P, "P") || get_f(oQ, n, 4, &Q, "Q") || get_f(oB, n, 1, &B, "B")
        || get_f(oG, n, 1, &G, "G") || get_i(oS, n, &S, "S"))
        goto done;
    if (get_w(oV, n * 24, &vb, "V")) goto done;
    hv = 1;
    if (get_w(oSt, n, &st, "ST")) goto done;
    hst = 1;
    int code = check_quats(&P, n);
    if (!code) code = check_quats(&Q, n);
    if (!code) code = check_metric(&B, &G, n);
    if (!code) code = check_side(&S, n);
    Py_ssize_t nrej = 0;
    if (!code) {
        double *v = (double *)vb.buf;
        char *sp = (char *)st.buf;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < n; i++) {
            quat p = get_quat(&P, i, normalize), q = get_quat(&Q, i, normalize);
            int right = iget(&S, i) != 0;
            quat r = right ? qmul(p, qconj(q)) : qmul(qconj(p), q);
            double I[3] = {1.0, B.p[B.step * i], G.p[G.step * i]};
            double u[3];
            int acc = log_id_one(r, I, tol, max_iter, u);
            double sg = right ? -1.0 : 1.0;
            if (acc) {
                v[3 * i] = sg * u[0]; v[3 * i + 1] = sg * u[1]; v[3 * i + 2] = sg * u[2];
            } else {
                v[3 * i] = v[3 * i + 1] = v[3 * i + 2] = 0.0;
                nrej++;
            }
            sp[i] = (char)acc;
        }
        Py_END_ALLOW_THREADS
    }
    ret = Py_BuildValue("in", code, nrej);
done:
    frel(&P); frel(&Q); frel(&B); frel(&G); irel(&S);
    if (hv) PyBuffer_Release(&vb);
    if (hst) PyBuffer_Release(&st);
    return ret;
}

/* ------------------------------------------------------------------------ */
/* prepared geodesics (geodesic.Geodesics)                                  */
/* ------------------------------------------------------------------------ */

typedef struct {
    double kind;          /* 0, 1, 2: symmetric top with that distinct axis; 3: elliptic */
    double right;
    double p[4];          /* p (symmetric), or pre = (left p, right conj(p)) ⊗ B(m) */
    double u[3];          /* ±v */
    double I[3];
    ellc C;
} prepc;

#define PREP_NC ((Py_ssize_t)(sizeof(prepc) / sizeof(double)))

static PyObject *ck_prep(PyObject *self, PyObject *args)
{
    PyObject *oP, *oV, *oB, *oG, *oS, *oC;
    int normalize;
    if (!PyArg_ParseTuple(args, "OOOOOpO", &oP, &oV, &oB, &oG, &oS, &normalize, &oC)) return NULL;
    farg P = {0}, V = {0}, B = {0}, G = {0};
    iarg S = {0};
    Py_buffer cb;
    int hc = 0;
    PyObject *ret = NULL;
    if (PyObject_GetBuffer(oP, &P.buf, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    Py_ssize_t n = P.buf.len / 32;
    PyBuffer_Release(&P.buf);
    if (get_f(oP, n, 4, &P, "P") || get_f(oV, n, 3, &V, "V") || get_f(oB, n, 1, &B, "B")
        || get_f(oG, n, 1, &G, "G") || get_i(oS, n, &S, "S"))
        goto done;
    if (get_w(oC, n * (Py_ssize_t)sizeof(prepc), &cb, "CONST")) goto done;
    hc = 1;
    int code = check_quats(&P, n);
    if (!code) code = check_finite(&V, n, 3);
    if (!code) code = check_metric(&B, &G, n);
    if (!code) code = check_side(&S, n);
    if (!code) {
        prepc *C = (prepc *)cb.buf;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < n; i++) {
            prepc *c = C + i;
            memset(c, 0, sizeof *c);
            int right = iget(&S, i) != 0;
            double sg = right ? -1.0 : 1.0;
            const double *v = V.p + V.step * i;
            quat p = get_quat(&P, i, normalize);
            c->right = right;
            c->u[0] = sg * v[0]; c->u[1] = sg * v[1]; c->u[2] = sg * v[2];
            c->I[0] = 1.0; c->I[1] = B.p[B.step * i]; c->I[2] = G.p[G.step * i];
            int ax = sym_axis(c->I[0], c->I[1], c->I[2]);
            if (ax >= 0) {
                c->kind = ax;
                c->p[0] = p.w; c->p[1] = p.x; c->p[2] = p.y; c->p[3] = p.z;
            } else {
                c->kind = 3;
                ell_setup(c->u[0], c->u[1], c->u[2], c->I[0], c->I[1], c->I[2], &c->C);
                quat pin = right ? qconj(p) : p;
                quat B0 = {c->C.B0w, c->C.B0x, c->C.B0y, c->C.B0z};
                quat pre = c->C.ident ? pin : qmul(pin, B0);
                c->p[0] = pre.w; c->p[1] = pre.x; c->p[2] = pre.y; c->p[3] = pre.z;
            }
        }
        Py_END_ALLOW_THREADS
    }
    ret = PyLong_FromLong(code);
done:
    frel(&P); frel(&V); frel(&B); frel(&G); irel(&S);
    if (hc) PyBuffer_Release(&cb);
    return ret;
}

static PyObject *ck_prep_eval(PyObject *self, PyObject *args)
{
    PyObject *oC, *oIdx, *oT, *oOut, *oBad;
    if (!PyArg_ParseTuple(args, "OOOOO", &oC, &oIdx, &oT, &oOut, &oBad)) return NULL;
    Py_buffer cb, out, bad;
    int hc = 0, hout = 0, hbad = 0;
    farg T = {0};
    iarg X = {0};
    PyObject *ret = NULL;
    if (PyObject_GetBuffer(oC, &cb, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    hc = 1;
    Py_ssize_t ng = cb.len / (Py_ssize_t)sizeof(prepc);
    if (cb.len != ng * (Py_ssize_t)sizeof(prepc)) {
        PyErr_SetString(PyExc_ValueError, "CONST: not a whole number of geodesics");
        goto done;
    }
    if (PyObject_GetBuffer(oOut, &out, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) goto done;
    hout = 1;
    Py_ssize_t m = out.len / 32;
    int hasX = oIdx != Py_None;
    if (!hasX && m != ng) {
        PyErr_SetString(PyExc_ValueError, "OUT: one sample per geodesic expected without IDX");
        goto done;
    }
    if ((hasX && get_i(oIdx, m, &X, "IDX")) || get_f(oT, m, 1, &T, "T")) goto done;
    if (get_w(oBad, m, &bad, "BAD")) goto done;
    hbad = 1;
    int code = check_finite(&T, m, 1);
    if (!code && hasX) {
        Py_ssize_t mx = X.step ? m : 1;
        for (Py_ssize_t i = 0; i < mx; i++) {
            int64_t k = iget(&X, i);
            if (k < 0 || k >= ng) { code = 5; break; }
        }
    }
    Py_ssize_t nbad = 0;
    if (!code) {
        const prepc *C = (const prepc *)cb.buf;
        double *o = (double *)out.buf;
        char *bd = (char *)bad.buf;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < m; i++) {
            const prepc *c = C + (hasX ? iget(&X, i) : i);
            double t = T.p[T.step * i];
            quat r;
            if (c->kind < 3) {
                quat p = {c->p[0], c->p[1], c->p[2], c->p[3]};
                quat e = exp_sym(c->u[0] * t, c->u[1] * t, c->u[2] * t, c->I[0], c->I[1], c->I[2], (int)c->kind);
                r = c->right ? qmul(qconj(e), p) : qmul(p, e);
            } else {
                quat pre = {c->p[0], c->p[1], c->p[2], c->p[3]};
                quat h = ell_eval(&c->C, 1, t, &pre);
                double sg = c->right ? -1.0 : 1.0;
                r.w = h.w; r.x = sg * h.x; r.y = sg * h.y; r.z = sg * h.z;
            }
            o[4 * i] = r.w; o[4 * i + 1] = r.x; o[4 * i + 2] = r.y; o[4 * i + 3] = r.z;
            int fin = finite4(&r.w);
            bd[i] = !fin;
            nbad += !fin;
        }
        Py_END_ALLOW_THREADS
    }
    ret = Py_BuildValue("in", code, nbad);
done:
    if (hc) PyBuffer_Release(&cb);
    if (hout) PyBuffer_Release(&out);
    if (hbad) PyBuffer_Release(&bad);
    frel(&T); irel(&X);
    return ret;
}

/* ------------------------------------------------------------------------ */
/* internals exposed for the tests                                          */
/* ------------------------------------------------------------------------ */

static PyObject *ck_carlson(PyObject *self, PyObject *args)
{
    double x, y, z, p;
    if (!PyArg_ParseTuple(args, "dddd", &x, &y, &z, &p)) return NULL;
    return Py_BuildValue("ddd", carlson_rf(x, y, z), carlson_rj(x, y, z, p), ellipkm1(p));
}

/* ------------------------------------------------------------------------ */
/* forward kinematics and the transform error (metrics.joint_max_errors)     */

/* One joint of forward kinematics without scales: w = (world quaternion, position) from the
   local rotation r, translation t and the parent's w (a, or NULL for a root); the arithmetic
   of kinematics.forward (quaternion.rotate, quaternion.mul), expression by expression. */
static inline void fk_joint(const double *r, const double *t, const double *a, double *w)
{
    if (!a) {
        w[0] = r[0]; w[1] = r[1]; w[2] = r[2]; w[3] = r[3];
        w[4] = t[0]; w[5] = t[1]; w[6] = t[2];
        return;
    }
    double qw = a[0], ux = a[1], uy = a[2], uz = a[3];
    double vx = t[0], vy = t[1], vz = t[2];
    double tx = 2.0 * (uy * vz - uz * vy);
    double ty = 2.0 * (uz * vx - ux * vz);
    double tz = 2.0 * (ux * vy - uy * vx);
    w[4] = a[4] + (vx + qw * tx + (uy * tz - uz * ty));
    w[5] = a[5] + (vy + qw * ty + (uz * tx - ux * tz));
    w[6] = a[6] + (vz + qw * tz + (ux * ty - uy * tx));
    double bw = r[0], bx = r[1], by = r[2], bz = r[3];
    w[0] = qw * bw - ux * bx - uy * by - uz * bz;
    w[1] = qw * bx + ux * bw + uy * bz - uz * by;
    w[2] = qw * by - ux * bz + uy * bw + uz * bx;
    w[3] = qw * bz + ux * by - uy * bx + uz * bw;
}

/* The rotation matrix of unit quaternion q (quaternion.to_matrix). */
static inline void quat_matrix(const double *q, double m[3][3])
{
    double qw = q[0], x = q[1], y = q[2], z = q[3];
    m[0][0] = 1 - 2 * (y * y + z * z);
    m[0][1] = 2 * (x * y - qw * z);
    m[0][2] = 2 * (x * z + qw * y);
    m[1][0] = 2 * (x * y + qw * z);
    m[1][1] = 1 - 2 * (x * x + z * z);
    m[1][2] = 2 * (y * z - qw * x);
    m[2][0] = 2 * (x * z - qw * y);
    m[2][1] = 2 * (y * z + qw * x);
    m[2][2] = 1 - 2 * (x * x + y * y);
}

/* forward(PARENTS, ROT, TRA, WROT, POS) -> 0: kinematics.forward without scales; N*J poses. */
static PyObject *ck_forward(PyObject *self, PyObject *args)
{
    PyObject *oPar, *oR, *oT, *oW, *oP;
    if (!PyArg_ParseTuple(args, "OOOOO", &oPar, &oR, &oT, &oW, &oP)) return NULL;
    Py_buffer bp, br, bt, bw, bo;
    int got = 0;
    PyObject *ret = NULL;
    if (PyObject_GetBuffer(oPar, &bp, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    got = 1;
    if (PyObject_GetBuffer(oR, &br, PyBUF_C_CONTIGUOUS) < 0) goto done;
    got = 2;
    if (PyObject_GetBuffer(oT, &bt, PyBUF_C_CONTIGUOUS) < 0) goto done;
    got = 3;
    if (PyObject_GetBuffer(oW, &bw, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) goto done;
    got = 4;
    if (PyObject_GetBuffer(oP, &bo, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) goto done;
    got = 5;
    Py_ssize_t J = bp.len / 8;
    if (J < 1 || bp.len != J * 8 || br.len % (J * 32)) {
        PyErr_SetString(PyExc_ValueError, "forward: PARENTS / ROT sizes"); goto done;
    }
    Py_ssize_t N = br.len / (J * 32);
    if (bt.len != N * J * 24 || bw.len != N * J * 32 || bo.len != N * J * 24) {
        PyErr_SetString(PyExc_ValueError, "forward: TRA / WROT / POS sizes"); goto done;
    }
    const int64_t *par = (const int64_t *)bp.buf;
    for (Py_ssize_t j = 0; j < J; j++)
        if (par[j] >= j) { PyErr_SetString(PyExc_ValueError, "forward: parents must come first"); goto done; }
    const double *R = (const double *)br.buf, *T = (const double *)bt.buf;
    double *W = (double *)bw.buf, *P = (double *)bo.buf;
    double *wq = (double *)PyMem_Malloc((size_t)J * 7 * sizeof(double));
    if (!wq) { PyErr_NoMemory(); goto done; }
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t n = 0; n < N; n++) {
        for (Py_ssize_t j = 0; j < J; j++) {
            double *w = wq + j * 7;
            fk_joint(R + (n * J + j) * 4, T + (n * J + j) * 3, par[j] < 0 ? NULL : wq + par[j] * 7, w);
            double *wo = W + (n * J + j) * 4, *po = P + (n * J + j) * 3;
            wo[0] = w[0]; wo[1] = w[1]; wo[2] = w[2]; wo[3] = w[3];
            po[0] = w[4]; po[1] = w[5]; po[2] = w[6];
        }
    }
    Py_END_ALLOW_THREADS
    PyMem_Free(wq);
    ret = PyLong_FromLong(0);
done:
    if (got >= 5) PyBuffer_Release(&bo);
    if (got >= 4) PyBuffer_Release(&bw);
    if (got >= 3) PyBuffer_Release(&bt);
    if (got >= 2) PyBuffer_Release(&br);
    if (got >= 1) PyBuffer_Release(&bp);
    return ret;
}

/* shell_points(POS, WROT, SHELL, OUT) -> 0: kinematics.points with k = 4 and no scales: per pose
   (M poses) the origin, then pos + shell * (column k of the world rotation), k = x, y, z;
   SHELL holds 1 value or one per joint (J, the poses' last index running over joints). */
static PyObject *ck_shell_points(PyObject *self, PyObject *args)
{
    PyObject *oP, *oW, *oS, *oO;
    if (!PyArg_ParseTuple(args, "OOOO", &oP, &oW, &oS, &oO)) return NULL;
    Py_buffer bp, bw, bs, bo;
    int got = 0;
    PyObject *ret = NULL;
    if (PyObject_GetBuffer(oP, &bp, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    got = 1;
    if (PyObject_GetBuffer(oW, &bw, PyBUF_C_CONTIGUOUS) < 0) goto done;
    got = 2;
    if (PyObject_GetBuffer(oS, &bs, PyBUF_C_CONTIGUOUS) < 0) goto done;
    got = 3;
    if (PyObject_GetBuffer(oO, &bo, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) goto done;
    got = 4;
    Py_ssize_t M = bp.len / 24, S = bs.len / 8;
    if (bp.len != M * 24 || bw.len != M * 32 || bo.len != M * 96 || S < 1 || bs.len != S * 8 || M % S) {
        PyErr_SetString(PyExc_ValueError, "shell_points: POS / WROT / SHELL / OUT sizes"); goto done;
    }
    const double *P = (const double *)bp.buf, *W = (const double *)bw.buf, *D = (const double *)bs.buf;
    double *O = (double *)bo.buf;
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t i = 0; i < M; i++) {
        const double *p = P + 3 * i;
        double d = D[S == 1 ? 0 : i % S], m[3][3];
        quat_matrix(W + 4 * i, m);
        double *o = O + 12 * i;
        o[0] = p[0]; o[1] = p[1]; o[2] = p[2];
        for (int k = 0; k < 3; k++) {
            o[3 + 3 * k] = p[0] + d * m[0][k];
            o[4 + 3 * k] = p[1] + d * m[1][k];
            o[5 + 3 * k] = p[2] + d * m[2][k];
        }
    }
    Py_END_ALLOW_THREADS
    ret = PyLong_FromLong(0);
done:
    if (got >= 4) PyBuffer_Release(&bo);
    if (got >= 3) PyBuffer_Release(&bs);
    if (got >= 2) PyBuffer_Release(&bw);
    if (got >= 1) PyBuffer_Release(&bp);
    return ret;
}

static PyObject *ck_joint_errors(PyObject *self, PyObject *args)
{
    PyObject *oPar, *oR, *oT, *oRef, *oOut;
    double shell;
    int K;
    if (!PyArg_ParseTuple(args, "OOOOdiO", &oPar, &oR, &oT, &oRef, &shell, &K, &oOut)) return NULL;
    Py_buffer bp, br, bt, bf, bo;
    int got = 0;
    PyObject *ret = NULL;
    if (PyObject_GetBuffer(oPar, &bp, PyBUF_C_CONTIGUOUS) < 0) return NULL;
    got = 1;
    if (PyObject_GetBuffer(oR, &br, PyBUF_C_CONTIGUOUS) < 0) goto done;
    got = 2;
    if (PyObject_GetBuffer(oT, &bt, PyBUF_C_CONTIGUOUS) < 0) goto done;
    got = 3;
    if (PyObject_GetBuffer(oRef, &bf, PyBUF_C_CONTIGUOUS) < 0) goto done;
    got = 4;
    if (PyObject_GetBuffer(oOut, &bo, PyBUF_C_CONTIGUOUS | PyBUF_WRITABLE) < 0) goto done;
    got = 5;
    if (K != 1 && K != 4) { PyErr_SetString(PyExc_ValueError, "K must be 1 or 4"); goto done; }
    Py_ssize_t J = bp.len / 8;
    if (J < 1 || bp.len != J * 8 || br.len % (J * 32)) {
        PyErr_SetString(PyExc_ValueError, "joint_errors: PARENTS / ROT sizes"); goto done;
    }
    Py_ssize_t N = br.len / (J * 32);
    if (bt.len != N * J * 24 || bf.len != N * J * K * 24 || bo.len != N * J * 8) {
        PyErr_SetString(PyExc_ValueError, "joint_errors: TRA / REF / OUT sizes"); goto done;
    }
    const int64_t *par = (const int64_t *)bp.buf;
    for (Py_ssize_t j = 0; j < J; j++)
        if (par[j] >= j) { PyErr_SetString(PyExc_ValueError, "joint_errors: parents must come first"); goto done; }
    const double *R = (const double *)br.buf, *T = (const double *)bt.buf, *F = (const double *)bf.buf;
    double *O = (double *)bo.buf;
    double *wq = (double *)PyMem_Malloc((size_t)J * 7 * sizeof(double));
    if (!wq) { PyErr_NoMemory(); goto done; }
    Py_BEGIN_ALLOW_THREADS
    for (Py_ssize_t n = 0; n < N; n++) {
        for (Py_ssize_t j = 0; j < J; j++) {
            const double *r = R + (n * J + j) * 4, *t = T + (n * J + j) * 3;
            double *w = wq + j * 7;              /* world quaternion (4), position (3) */
            fk_joint(r, t, par[j] < 0 ? NULL : wq + par[j] * 7, w);
            const double *f = F + (n * J + j) * K * 3;
            double dx = w[4] - f[0], dy = w[5] - f[1], dz = w[6] - f[2];
            double e = sqrt(dx * dx + dy * dy + dz * dz);
            if (K == 4) {
                double m[3][3];
                quat_matrix(w, m);
                for (int k = 0; k < 3; k++) {
                    const double *g = f + 3 * (k + 1);
                    double px = w[4] + shell * m[0][k], py = w[5] + shell * m[1][k], pz = w[6] + shell * m[2][k];
                    double ex = px - g[0], ey = py - g[1], ez = pz - g[2];
                    double d = sqrt(ex * ex + ey * ey + ez * ez);
                    if (!(d <= e)) e = d;       /* NaN propagates as the maximum */
                }
            }
            O[n * J + j] = e;
        }
    }
    Py_END_ALLOW_THREADS
    PyMem_Free(wq);
    ret = PyLong_FromLong(0);
done:
    if (got >= 5) PyBuffer_Release(&bo);
    if (got >= 4) PyBuffer_Release(&bf);
    if (got >= 3) PyBuffer_Release(&bt);
    if (got >= 2) PyBuffer_Release(&br);
    if (got >= 1) PyBuffer_Release(&bp);
    return ret;
}

/* ---------------------------------------------------------------------------
 * version-3 sampling (docs/format.md §5, §6): symmetric-top exponential and the
 * segment lookup of keyed rotation tracks, for geoanim.sampler
 * ------------------------------------------------------------------------- */

static void top_expq(const double x[3], double q[4])
{
    double th2 = x[0] * x[0] + x[1] * x[1] + x[2] * x[2];
    double th = sqrt(th2), s, c;
    if (th < 1e-3) {
        s = 0.5 - th2 / 48.0 + th2 * th2 / 3840.0;
        c = 1.0 - th2 / 8.0 + th2 * th2 / 384.0;
    } else {
        s = sin(0.5 * th) / th;
        c = cos(0.5 * th);
    }
    q[0] = c; q[1] = s * x[0]; q[2] = s * x[1]; q[3] = s * x[2];
}

static void top_qmul(const double a[4], const double b[4], double o[4])
{
    double w = a[0] * b[0] - a[1] * b[1] - a[2] * b[2] - a[3] * b[3];
    double x = a[0] * b[1] + a[1] * b[0] + a[2] * b[3] - a[3] * b[2];
    double y = a[0] * b[2] - a[1] * b[3] + a[2] * b[0] + a[3] * b[1];
    double z = a[0] * b[3] + a[1] * b[2] - a[2] * b[1] + a[3] * b[0];
    o[0] = w; o[1] = x; o[2] = y; o[3] = z;
}

/* EXP(p, f v) of docs/format.md §5 */
static void top_exp1(const double p[4], const double v[3], double f, double beta, double gamma, int right,
                     double out[4])
{
    int d;
    double ip, idd;
    if (beta == gamma) { d = 0; ip = beta; idd = 1.0; }
    else if (gamma == 1.0) { d = 1; ip = 1.0; idd = beta; }
    else { d = 2; ip = 1.0; idd = gamma; }
    double sg = right ? -1.0 : 1.0;
    double u[3] = {sg * (f * v[0]), sg * (f * v[1]), sg * (f * v[2])};
    double m[3] = {u[0], beta * u[1], gamma * u[2]};
    double a[4], b[4], g[4], e[3] = {0.0, 0.0, 0.0};
    double mi[3] = {m[0] / ip, m[1] / ip, m[2] / ip};
    top_expq(mi, a);
    e[d] = (1.0 / idd - 1.0 / ip) * m[d];
    top_expq(e, b);
    top_qmul(a, b, g);
    if (!right) {
        top_qmul(p, g, out);
    } else {
        double gc[4] = {g[0], -g[1], -g[2], -g[3]};
        top_qmul(gc, p, out);
    }
}

/* the length of o's C-contiguous buffer in items of `size` bytes, or -1 with an exception */
static Py_ssize_t buf_len(PyObject *o, Py_ssize_t size)
{
    Py_buffer b;
    if (PyObject_GetBuffer(o, &b, PyBUF_C_CONTIGUOUS) < 0) return -1;
    Py_ssize_t n = b.len / size;
    PyBuffer_Release(&b);
    return n;
}

static int rbuf(PyObject *o, Py_buffer *b, Py_ssize_t nbytes, const char *name)
{
    if (PyObject_GetBuffer(o, b, PyBUF_C_CONTIGUOUS) < 0) return -1;
    if (b->len != nbytes) {
        PyErr_Format(PyExc_ValueError, "%s: buffer of %zd bytes, %zd expected", name, b->len, nbytes);
        PyBuffer_Release(b);
        return -1;
    }
    return 0;
}

/* top_sample(KEYS, VEL, FRAMES, START, VSTART, N, B, G, S, X, OUT): for T tracks and M
 * positions, OUT[m, t] = the rotation of track t at frame position X[m] (already clamped):
 * key start[t] + k with frames f_k <= x < f_{k+1} (binary search), u, EXP(q_k, u v_k); at or
 * past the last key, the last key.  KEYS (Nk, 4) f64, VEL (Nv, 3) f64, FRAMES (Nk,) i64,
 * START/VSTART/N/S (T,) i64, B/G (T,) f64, X (M,) f64, OUT (M, T, 4) f64. */
static PyObject *ck_top_sample(PyObject *self, PyObject *args)
{
    PyObject *o[11];
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOO", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &o[6], &o[7],
                          &o[8], &o[9], &o[10]))
        return NULL;
    Py_buffer b[11];
    int got = 0;
    PyObject *ret = NULL;
    Py_ssize_t nk = buf_len(o[0], 32);
    if (nk < 0) return NULL;
    Py_ssize_t nv = buf_len(o[1], 24);
    if (nv < 0) return NULL;
    Py_ssize_t T = buf_len(o[3], 8);
    if (T < 0) return NULL;
    Py_ssize_t M = buf_len(o[9], 8);
    if (M < 0) return NULL;
    const Py_ssize_t sizes[10] = {nk * 32, nv * 24, nk * 8, T * 8, T * 8, T * 8, T * 8, T * 8, T * 8, M * 8};
    static const char *names[10] = {"KEYS", "VEL", "FRAMES", "START", "VSTART", "N", "B", "G", "S", "X"};
    for (; got < 10; got++)
        if (rbuf(o[got], &b[got], sizes[got], names[got])) goto done;
    if (get_w(o[10], M * T * 32, &b[10], "OUT")) goto done;
    got = 11;
    {
        const double *K = b[0].buf, *V = b[1].buf, *Bt = b[6].buf, *Gt = b[7].buf, *X = b[9].buf;
        const long long *Fr = b[2].buf, *St = b[3].buf, *Vs = b[4].buf, *N = b[5].buf, *S = b[8].buf;
        double *O = b[10].buf;
        for (Py_ssize_t t = 0; t < T; t++) {
            if (St[t] < 0 || N[t] < 1 || St[t] + N[t] >= nk || Vs[t] < 0 || Vs[t] + N[t] > nv) {
                PyErr_SetString(PyExc_ValueError, "top_sample: track out of range");
                goto done;
            }
        }
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t m = 0; m < M; m++) {
            double x = X[m];
            for (Py_ssize_t t = 0; t < T; t++) {
                const long long *f = Fr + St[t];
                long long n = N[t];
                double *out = O + (m * T + t) * 4;
                if (x >= (double)f[n]) {
                    memcpy(out, K + (St[t] + n) * 4, 32);
                    continue;
                }
                long long lo = 0, hi = n - 1;          /* largest k with f[k] <= x */
                while (lo < hi) {
                    long long mid = (lo + hi + 1) / 2;
                    if ((double)f[mid] <= x) lo = mid; else hi = mid - 1;
                }
                double u = (x - (double)f[lo]) / ((double)f[lo + 1] - (double)f[lo]);
                top_exp1(K + (St[t] + lo) * 4, V + (Vs[t] + lo) * 3, u, Bt[t], Gt[t], S[t] != 0, out);
            }
        }
        Py_END_ALLOW_THREADS
    }
    ret = PyLong_FromLong(0);
done:
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    return ret;
}

/* top_exp(P, V, B, G, S, OUT): OUT[i] = EXP(P[i], V[i]) (docs/format.md §5), n elements:
 * P (n, 4), V (n, 3), B, G (n,) f64, S (n,) i64, OUT (n, 4) f64 */
static PyObject *ck_top_exp(PyObject *self, PyObject *args)
{
    PyObject *o[6];
    if (!PyArg_ParseTuple(args, "OOOOOO", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5])) return NULL;
    Py_buffer b[6];
    Py_ssize_t n = buf_len(o[2], 8);
    if (n < 0) return NULL;
    const Py_ssize_t sizes[5] = {n * 32, n * 24, n * 8, n * 8, n * 8};
    static const char *names[5] = {"P", "V", "B", "G", "S"};
    int got = 0;
    PyObject *ret = NULL;
    for (; got < 5; got++)
        if (rbuf(o[got], &b[got], sizes[got], names[got])) goto done;
    if (get_w(o[5], n * 32, &b[5], "OUT")) goto done;
    got = 6;
    {
        const double *P = b[0].buf, *V = b[1].buf, *B = b[2].buf, *G = b[3].buf;
        const long long *S = b[4].buf;
        double *O = b[5].buf;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < n; i++)
            top_exp1(P + 4 * i, V + 3 * i, 1.0, B[i], G[i], S[i] != 0, O + 4 * i);
        Py_END_ALLOW_THREADS
    }
    ret = PyLong_FromLong(0);
done:
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    return ret;
}

/* The transform error of one joint: the distance between its forward-kinematics origin w[4..6]
 * (w: world quaternion and position) and the source's sp, and with K = 4 the largest with the
 * three points at `shell` along the axes of both (the source's world rotation sw); NaN wins. */
static inline double point_error(const double *w, const double *sp, const double *sw, double shell, int K)
{
    double dx = w[4] - sp[0], dy = w[5] - sp[1], dz = w[6] - sp[2];
    double e = sqrt(dx * dx + dy * dy + dz * dz);
    if (K == 4) {
        double mm[3][3], g[3][3];
        quat_matrix(w, mm);
        quat_matrix(sw, g);
        for (int c = 0; c < 3; c++) {
            double rx = sp[0] + shell * g[0][c], ry = sp[1] + shell * g[1][c], rz = sp[2] + shell * g[2][c];
            double px = w[4] + shell * mm[0][c], py = w[5] + shell * mm[1][c], pz = w[6] + shell * mm[2][c];
            double ex = px - rx, ey = py - ry, ez = pz - rz;
            double d = sqrt(ex * ex + ey * ey + ez * ez);
            if (!(d <= e)) e = d;
        }
    }
    return e;
}

/* Checks of a subtree's arguments (sub_errors, sub_sweep): 0, or -1 with an exception. */
static int check_subtree(const char *fn, const long long *sub, Py_ssize_t m, Py_ssize_t J, const long long *spar,
                         const long long *keys, Py_ssize_t NK, Py_ssize_t F)
{
    for (Py_ssize_t k = 0; k < m; k++)
        if (sub[k] < 0 || sub[k] >= J) { PyErr_Format(PyExc_ValueError, "%s: SUB out of range", fn); return -1; }
    for (Py_ssize_t k = 0; k <= m; k++)
        if (spar[k] >= k || spar[k] < -1 || (k == 0 && spar[k] != -1)) {
            PyErr_Format(PyExc_ValueError, "%s: SPAR must start with -1, parents first", fn);
            return -1;
        }
    for (Py_ssize_t i = 0; i < NK; i++)
        if (keys[i] < 0 || keys[i] >= F || (i && keys[i] <= keys[i - 1])) {
            PyErr_Format(PyExc_ValueError, "%s: KEYS out of range or not increasing", fn);
            return -1;
        }
    return 0;
}

/* seg_errors(PAR, KEYED, ROT0, P, LV, TA, TB, A, B, SPOS, SWROT, shell, K, limit, ERR, WORST) -> 0:
 * the worst error of S candidate segments of the key selection (encoder.key_problem, SLERP
 * between keys, no scales).  Segment s runs from key frame A[s] to B[s]; each frame f strictly
 * inside, u = (f - A) / (B - A), has the keyed joints KEYED (T,) at P[s, t] (x) Exp(u LV[s, t])
 * (quaternion.slerp with its logarithm LV = Log(P* (x) Q) (S, T, 3) given), the other joints
 * at ROT0 (J, 4), the
 * translations TA[s] + u (TB[s] - TA[s]) (S, J, 3); its error is the largest over joints of
 * the distance between the forward-kinematics points and the source's: the origin SPOS[f]
 * (F, J, 3) and, with K = 4, the three points at `shell` along the axes of SWROT[f] (F, J, 4).
 * ERR[s] is the largest over the frames (0 without frames), WORST[s] the first frame reaching
 * it (-1 without frames).  With a finite `limit` the frames run from the middle outwards and
 * a segment stops at the first frame over it: ERR[s] <= limit exactly when the whole
 * segment's maximum is, and over the limit it is that frame's error (WORST[s] that frame). */
static inline void quat_of_rotvec(const double *v, double *q)
{
    double th = sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
    double half = 0.5 * th, th2 = th * th, sc;
    if (th < 1e-4) sc = 0.5 - th2 / 48.0 + th2 * th2 / 3840.0;
    else sc = sin(half) / th;
    q[0] = cos(half); q[1] = sc * v[0]; q[2] = sc * v[1]; q[3] = sc * v[2];
}

static PyObject *ck_seg_errors(PyObject *self, PyObject *args)
{
    PyObject *o[13];
    double shell;
    int K;
    double limit;
    if (!PyArg_ParseTuple(args, "OOOOOOOOOOOdidOO", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &o[6], &o[7],
                          &o[8], &o[9], &o[10], &shell, &K, &limit, &o[11], &o[12]))
        return NULL;
    if (K != 1 && K != 4) { PyErr_SetString(PyExc_ValueError, "seg_errors: K must be 1 or 4"); return NULL; }
    Py_ssize_t J = buf_len(o[0], 8), T = buf_len(o[1], 8), S = buf_len(o[7], 8), F = buf_len(o[9], 24);
    if (J < 0 || T < 0 || S < 0 || F < 0) return NULL;
    if (J < 1) { PyErr_SetString(PyExc_ValueError, "seg_errors: no joints"); return NULL; }
    F /= J;
    Py_buffer b[13];
    const Py_ssize_t sizes[11] = {J * 8, T * 8, J * 32, S * T * 32, S * T * 24, S * J * 24, S * J * 24,
                                  S * 8, S * 8, F * J * 24, F * J * 32};
    static const char *names[11] = {"PAR", "KEYED", "ROT0", "P", "LV", "TA", "TB", "A", "B", "SPOS", "SWROT"};
    int got = 0;
    PyObject *ret = NULL;
    double *scratch = NULL;
    for (; got < 11; got++)
        if (rbuf(o[got], &b[got], sizes[got], names[got])) goto done;
    if (get_w(o[11], S * 8, &b[11], "ERR")) goto done;
    got = 12;
    if (get_w(o[12], S * 8, &b[12], "WORST")) goto done;
    got = 13;
    {
        const long long *par = b[0].buf, *keyed = b[1].buf, *A = b[7].buf, *B = b[8].buf;
        const double *R0 = b[2].buf, *P = b[3].buf, *LV = b[4].buf, *TA = b[5].buf, *TB = b[6].buf;
        const double *SP = b[9].buf, *SW = b[10].buf;
        double *ERR = b[11].buf;
        long long *WORST = b[12].buf;
        for (Py_ssize_t j = 0; j < J; j++)
            if (par[j] >= j) { PyErr_SetString(PyExc_ValueError, "seg_errors: parents must come first"); goto done; }
        for (Py_ssize_t t = 0; t < T; t++)
            if (keyed[t] < 0 || keyed[t] >= J) { PyErr_SetString(PyExc_ValueError, "seg_errors: KEYED out of range"); goto done; }
        for (Py_ssize_t i = 0; i < S; i++)
            if (A[i] < 0 || B[i] < A[i] || B[i] > F) { PyErr_SetString(PyExc_ValueError, "seg_errors: A / B out of range"); goto done; }
        /* rot (J, 4), tra (J, 3), world (J, 7) */
        scratch = (double *)PyMem_Malloc((size_t)(J * 14 + 1) * sizeof(double));
        if (!scratch) { PyErr_NoMemory(); goto done; }
        double *rot = scratch, *tra = rot + 4 * J, *wq = tra + 3 * J;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t s = 0; s < S; s++) {
            long long a = A[s], c = B[s];
            double emax = -INFINITY;
            long long worst = -1;
            if (c - a - 1 <= 0) { ERR[s] = 0.0; WORST[s] = -1; continue; }
            const double *lv = LV + s * T * 3;
            for (Py_ssize_t j = 0; j < J; j++) {
                rot[4 * j] = R0[4 * j]; rot[4 * j + 1] = R0[4 * j + 1];
                rot[4 * j + 2] = R0[4 * j + 2]; rot[4 * j + 3] = R0[4 * j + 3];
            }
            long long nf = c - a - 1, lo = a + (c - a) / 2, hi = lo + 1;
            for (long long i = 0; i < nf; i++) {
                /* frame order: a + 1 .. c - 1, or with a finite limit from the middle outwards
                 * (alternately down from the middle and up from the frame after it), where a
                 * failing segment fails soonest */
                long long f = a + 1 + i;
                if (limit < INFINITY) {
                    if ((i % 2 == 0 && lo > a) || hi >= c) f = lo--;
                    else f = hi++;
                }
                double u = (double)(f - a) / (double)(c - a);
                for (Py_ssize_t t = 0; t < T; t++) {
                    const double *p = P + (s * T + t) * 4;
                    double uv[3] = {u * lv[3 * t], u * lv[3 * t + 1], u * lv[3 * t + 2]}, e[4];
                    quat_of_rotvec(uv, e);
                    quat pa = {p[0], p[1], p[2], p[3]}, ee = {e[0], e[1], e[2], e[3]};
                    quat r = qmul(pa, ee);
                    double *o = rot + 4 * keyed[t];
                    o[0] = r.w; o[1] = r.x; o[2] = r.y; o[3] = r.z;
                }
                const double *ta = TA + s * J * 3, *tb = TB + s * J * 3;
                for (Py_ssize_t k = 0; k < 3 * J; k++) tra[k] = ta[k] + u * (tb[k] - ta[k]);
                double ef = -INFINITY;
                int nan = 0;
                for (Py_ssize_t j = 0; j < J; j++) {
                    double *w = wq + 7 * j;
                    fk_joint(rot + 4 * j, tra + 3 * j, par[j] < 0 ? NULL : wq + 7 * par[j], w);
                    double e = point_error(w, SP + (f * J + j) * 3, SW + (f * J + j) * 4, shell, K);
                    if (e != e) nan = 1;
                    else if (e > ef) ef = e;
                }
                if (nan) ef = NAN;
                if (ef != ef) { emax = NAN; worst = c - 1; break; }
                if (ef > emax) { emax = ef; worst = f; }
                if (emax > limit) break;          /* over the limit: the rest cannot bring it back */
            }
            ERR[s] = emax;
            WORST[s] = worst;
        }
        Py_END_ALLOW_THREADS
    }
    ret = PyLong_FromLong(0);
done:
    PyMem_Free(scratch);
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    return ret;
}

/* sub_errors(SUB, SPAR, HASP, WP, WR, ROT, RJ, FR, TVAL, HELD, KEYS, SPOS, SWROT, shell, K, ES) -> 0:
 * the per-joint error of a subtree while one bone's keys are tried (encoder.per_bone, no
 * scales).  SUB (m,) the subtree's joints (SUB[0] the tried bone), SPAR (m + 1,) their parents
 * in the sub-skeleton whose joint 0 is a pseudo-root holding the bone's parent world transform
 * WP (F, 3) / WR (F, 4) at each frame (the identity when HASP is 0; a joint of parent -1 is a
 * root).  At frame FR[i] the bone
 * has rotation RJ[i] (n, 4), the other subtree joints ROT[FR[i], SUB[k]] (ROT (F, J, 4)); the
 * translations are TVAL (F, J, 3) interpolated linearly between the common key frames KEYS
 * (K,) (per_bone.KeyedVectors; TVAL[f] itself when K < 2), a joint with HELD[j] taking its
 * first frame's value.  ES[i, k] (n, m) is the largest distance between the subtree joint k's
 * forward-kinematics points and the source's: the origin SPOS[f] (F, J, 3) and, with K = 4,
 * the points at `shell` along the axes of SWROT[f] (F, J, 4) (kinematics.joint_point_errors). */
/* the subtree errors of one frame f (sub_errors / sub_sweep): es[k] for k < m, with the
 * bone's rotation rj; wq scratch of (m + 1) * 7 doubles */
static void sub_frame(long long f, const double *rj, Py_ssize_t m, Py_ssize_t J, const long long *sub,
                      const long long *spar, int hasp, const double *WP, const double *WR, const double *ROT,
                      const double *TV, const unsigned char *held, const long long *keys, Py_ssize_t NK,
                      const double *SP, const double *SW, double shell, int K, double *wq, double *es)
{
    double *w0 = wq;
    if (hasp) {
        const double *r = WR + 4 * f, *t = WP + 3 * f;
        w0[0] = r[0]; w0[1] = r[1]; w0[2] = r[2]; w0[3] = r[3]; w0[4] = t[0]; w0[5] = t[1]; w0[6] = t[2];
    } else {
        w0[0] = 1.0; w0[1] = w0[2] = w0[3] = 0.0; w0[4] = w0[5] = w0[6] = 0.0;
    }
    long long ka = 0, kb = 0;
    double u = 0.0;
    if (NK >= 2) {             /* searchsorted(keys, f, 'right') - 1, clipped to [0, NK - 2] */
        Py_ssize_t lo = 0, hi = NK;
        while (lo < hi) { Py_ssize_t mid = (lo + hi) / 2; if (keys[mid] <= f) lo = mid + 1; else hi = mid; }
        Py_ssize_t s = lo - 1;
        if (s < 0) s = 0;
        if (s > NK - 2) s = NK - 2;
        ka = keys[s]; kb = keys[s + 1];
        u = (double)(f - ka) / (double)(kb - ka);
    }
    for (Py_ssize_t k = 0; k < m; k++) {
        long long j = sub[k];
        const double *r = k == 0 ? rj : ROT + (f * J + j) * 4;
        double t[3];
        if (NK >= 2) {
            const double *va = TV + ((held[j] ? 0 : ka) * J + j) * 3, *vb = TV + ((held[j] ? 0 : kb) * J + j) * 3;
            for (int c = 0; c < 3; c++) t[c] = va[c] + u * (vb[c] - va[c]);
        } else {
            const double *v = TV + ((held[j] ? 0 : f) * J + j) * 3;
            t[0] = v[0]; t[1] = v[1]; t[2] = v[2];
        }
        double *w = wq + 7 * (k + 1);
        fk_joint(r, t, spar[k + 1] < 0 ? NULL : wq + 7 * spar[k + 1], w);
        es[k] = point_error(w, SP + (f * J + j) * 3, SW + (f * J + j) * 4, shell, K);
    }
}

static PyObject *ck_sub_errors(PyObject *self, PyObject *args)
{
    PyObject *o[16];
    double shell;
    int hasp, K;
    if (!PyArg_ParseTuple(args, "OOiOOOOOOOOOOdiO", &o[0], &o[1], &hasp, &o[3], &o[4], &o[5], &o[6], &o[7],
                          &o[8], &o[9], &o[10], &o[11], &o[12], &shell, &K, &o[15]))
        return NULL;
    if (K != 1 && K != 4) { PyErr_SetString(PyExc_ValueError, "sub_errors: K must be 1 or 4"); return NULL; }
    Py_ssize_t m = buf_len(o[0], 8), n = buf_len(o[7], 8), J = buf_len(o[9], 1), NK = buf_len(o[10], 8);
    Py_ssize_t FJ = buf_len(o[8], 24);
    if (m < 0 || n < 0 || J < 0 || NK < 0 || FJ < 0) return NULL;
    if (m < 1 || J < 1) { PyErr_SetString(PyExc_ValueError, "sub_errors: empty subtree"); return NULL; }
    Py_ssize_t F = FJ / J;
    Py_buffer b[16];
    int idx[13] = {0, 1, 3, 4, 5, 6, 7, 8, 9, 10, 11, 12, 15};
    const Py_ssize_t sizes[12] = {m * 8, (m + 1) * 8, hasp ? F * 24 : -1, hasp ? F * 32 : -1, F * J * 32, n * 32,
                                  n * 8, F * J * 24, J, NK * 8, F * J * 24, F * J * 32};
    static const char *names[12] = {"SUB", "SPAR", "WP", "WR", "ROT", "RJ", "FR", "TVAL", "HELD", "KEYS", "SPOS", "SWROT"};
    int got = 0;
    PyObject *ret = NULL;
    double *scratch = NULL;
    for (; got < 12; got++) {
        if (sizes[got] < 0) {          /* no parent transform: any buffer */
            if (PyObject_GetBuffer(o[idx[got]], &b[got], PyBUF_C_CONTIGUOUS) < 0) goto done;
        } else if (rbuf(o[idx[got]], &b[got], sizes[got], names[got])) goto done;
    }
    if (get_w(o[15], n * m * 8, &b[12], "ES")) goto done;
    got = 13;
    {
        const long long *sub = b[0].buf, *spar = b[1].buf, *fr = b[6].buf, *keys = b[9].buf;
        const double *WP = b[2].buf, *WR = b[3].buf, *ROT = b[4].buf, *RJ = b[5].buf, *TV = b[7].buf;
        const unsigned char *held = b[8].buf;
        const double *SP = b[10].buf, *SW = b[11].buf;
        double *ES = b[12].buf;
        if (check_subtree("sub_errors", sub, m, J, spar, keys, NK, F)) goto done;
        for (Py_ssize_t i = 0; i < n; i++)
            if (fr[i] < 0 || fr[i] >= F) { PyErr_SetString(PyExc_ValueError, "sub_errors: FR out of range"); goto done; }
        scratch = (double *)PyMem_Malloc((size_t)((m + 1) * 7) * sizeof(double));
        if (!scratch) { PyErr_NoMemory(); goto done; }
        double *wq = scratch;
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t i = 0; i < n; i++)
            sub_frame(fr[i], RJ + 4 * i, m, J, sub, spar, hasp, WP, WR, ROT, TV, held, keys, NK, SP, SW, shell, K,
                      wq, ES + i * m);
        Py_END_ALLOW_THREADS
    }
    ret = PyLong_FromLong(0);
done:
    PyMem_Free(scratch);
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    return ret;
}

/* sub_sweep(SUB, SPAR, HASP, WP, WR, ROT, A, C, PA, LV, EOUT, ECUR, TVAL, HELD, KEYS, SPOS, SWROT,
 * shell, K, target, DROP) -> frames evaluated: one pass of the per-bone removal
 * (encoder.per_bone._subtree_removal) for bone SUB[0] (SLERP).  Segment s merges the bone's keys
 * A[s] < C[s] (disjoint segments); at each frame f strictly inside, u = (f - A) / (C - A), the
 * bone's rotation is PA[s] (x) Exp(u LV[s]) (quaternion.slerp, LV (S, 3) the logarithm of
 * PA* (x) PB), the subtree's errors es are those of sub_errors, and the frame's error is
 * max(EOUT[f], max_k es[k]) (F,).  DROP[s] = 1 when the largest over the segment's frames is
 * <= target; then ROT[f, SUB[0]] (F, J, 4) and ECUR[f, SUB[k]] (F, J) take the frame's values. */
static PyObject *ck_sub_sweep(PyObject *self, PyObject *args)
{
    PyObject *o[21];
    double shell, target;
    int hasp, K;
    if (!PyArg_ParseTuple(args, "OOiOOOOOOOOOOOOOOdidO", &o[0], &o[1], &hasp, &o[3], &o[4], &o[5], &o[6], &o[7],
                          &o[8], &o[9], &o[10], &o[11], &o[12], &o[13], &o[14], &o[15], &o[16], &shell, &K,
                          &target, &o[20]))
        return NULL;
    if (K != 1 && K != 4) { PyErr_SetString(PyExc_ValueError, "sub_sweep: K must be 1 or 4"); return NULL; }
    Py_ssize_t m = buf_len(o[0], 8), S = buf_len(o[6], 8), J = buf_len(o[13], 1), NK = buf_len(o[14], 8);
    Py_ssize_t FJ = buf_len(o[12], 24);
    if (m < 0 || S < 0 || J < 0 || NK < 0 || FJ < 0) return NULL;
    if (m < 1 || J < 1) { PyErr_SetString(PyExc_ValueError, "sub_sweep: empty subtree"); return NULL; }
    Py_ssize_t F = FJ / J;
    Py_buffer b[18];
    int idx[17] = {0, 1, 3, 4, 6, 7, 8, 9, 10, 12, 13, 14, 15, 16, 5, 11, 20};
    const Py_ssize_t sizes[14] = {m * 8, (m + 1) * 8, hasp ? F * 24 : -1, hasp ? F * 32 : -1, S * 8, S * 8,
                                  S * 32, S * 24, F * 8, F * J * 24, J, NK * 8, F * J * 24, F * J * 32};
    static const char *names[14] = {"SUB", "SPAR", "WP", "WR", "A", "C", "PA", "LV", "EOUT", "TVAL", "HELD",
                                    "KEYS", "SPOS", "SWROT"};
    int got = 0;
    PyObject *ret = NULL;
    double *scratch = NULL;
    Py_ssize_t evals = 0;
    for (; got < 14; got++) {
        if (sizes[got] < 0) {
            if (PyObject_GetBuffer(o[idx[got]], &b[got], PyBUF_C_CONTIGUOUS) < 0) goto done;
        } else if (rbuf(o[idx[got]], &b[got], sizes[got], names[got])) goto done;
    }
    if (get_w(o[5], F * J * 32, &b[14], "ROT")) goto done;
    got = 15;
    if (get_w(o[11], F * J * 8, &b[15], "ECUR")) goto done;
    got = 16;
    if (get_w(o[20], S, &b[16], "DROP")) goto done;
    got = 17;
    {
        const long long *sub = b[0].buf, *spar = b[1].buf, *A = b[4].buf, *C = b[5].buf, *keys = b[11].buf;
        const double *WP = b[2].buf, *WR = b[3].buf, *PA = b[6].buf, *LV = b[7].buf, *EOUT = b[8].buf;
        const double *TV = b[9].buf, *SP = b[12].buf, *SW = b[13].buf;
        const unsigned char *held = b[10].buf;
        double *ROT = b[14].buf, *ECUR = b[15].buf;
        unsigned char *DROP = b[16].buf;
        if (check_subtree("sub_sweep", sub, m, J, spar, keys, NK, F)) goto done;
        Py_ssize_t longest = 0;
        for (Py_ssize_t i = 0; i < S; i++) {
            if (A[i] < 0 || C[i] <= A[i] || C[i] >= F || (i && A[i] < C[i - 1])) {
                PyErr_SetString(PyExc_ValueError, "sub_sweep: segments out of range or overlapping"); goto done;
            }
            if (C[i] - A[i] - 1 > longest) longest = C[i] - A[i] - 1;
        }
        /* world (m + 1) x 7, per frame of a segment: the bone's rotation (4) and errors (m) */
        scratch = (double *)PyMem_Malloc((size_t)((m + 1) * 7 + (longest + 1) * (m + 4)) * sizeof(double));
        if (!scratch) { PyErr_NoMemory(); goto done; }
        double *wq = scratch, *fr = wq + (m + 1) * 7;
        long long j0 = sub[0];
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t s = 0; s < S; s++) {
            long long a = A[s], c = C[s];
            const double *pa = PA + 4 * s, *lv = LV + 3 * s;
            double emax = -INFINITY;
            int nan = 0;
            for (long long f = a + 1; f < c; f++) {
                double *row = fr + (f - a - 1) * (m + 4);
                double u = (double)(f - a) / (double)(c - a);
                double uv[3] = {u * lv[0], u * lv[1], u * lv[2]}, e[4];
                quat_of_rotvec(uv, e);
                quat qa = {pa[0], pa[1], pa[2], pa[3]}, qe = {e[0], e[1], e[2], e[3]};
                quat r = qmul(qa, qe);
                row[0] = r.w; row[1] = r.x; row[2] = r.y; row[3] = r.z;
                sub_frame(f, row, m, J, sub, spar, hasp, WP, WR, ROT, TV, held, keys, NK, SP, SW, shell, K, wq,
                          row + 4);
                double ef = EOUT[f];
                if (ef != ef) nan = 1;
                for (Py_ssize_t k = 0; k < m; k++) {
                    double x = row[4 + k];
                    if (x != x) nan = 1;
                    else if (x > ef) ef = x;
                }
                if (ef > emax) emax = ef;
            }
            evals += c - a - 1;
            int drop = !nan && emax <= target;
            DROP[s] = (unsigned char)drop;
            if (drop) {
                for (long long f = a + 1; f < c; f++) {
                    const double *row = fr + (f - a - 1) * (m + 4);
                    double *q = ROT + (f * J + j0) * 4;
                    q[0] = row[0]; q[1] = row[1]; q[2] = row[2]; q[3] = row[3];
                    for (Py_ssize_t k = 0; k < m; k++) ECUR[f * J + sub[k]] = row[4 + k];
                }
            }
        }
        Py_END_ALLOW_THREADS
    }
    ret = PyLong_FromSsize_t(evals);
done:
    PyMem_Free(scratch);
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    return ret;
}

/* top_close(Q0, TGT, N, B, G, S, VSTEP, tol, max_iter, K, CODES, FAIL) -> nfail: the
 * closed-loop velocity codes of T version-3 rotation tracks (encoder.v3write.rotation_tracks).
 * Q0 (T, 4) f64 each track's decoded first key, TGT (T, K, 4) f64 its source keys (TGT[t, 0]
 * unused), N (T,) i64 segments per track (<= K - 1), B/G (T,) f64, S (T,) i64, VSTEP (T,) f64.
 * For k < N[t], with q the decoded key k: the target is TGT[t, k + 1], negated when its dot
 * product with q is negative; v the metric log from q to it (log_id_one on the normalized
 * inputs, as geodesic.log); codes clip(rint(v / vstep), +-(2^30 - 1)); the next q is e / |e|,
 * e = EXP(q, vstep * codes).  CODES (T, K - 1, 3) i64, zero past N[t].  A track whose log
 * does not converge at some key stops there with FAIL[t] = 1 (its codes are incomplete). */
static PyObject *ck_top_close(PyObject *self, PyObject *args)
{
    PyObject *o[9];
    double tol;
    int max_iter;
    Py_ssize_t K;
    if (!PyArg_ParseTuple(args, "OOOOOOOdinOO", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &o[6], &tol,
                          &max_iter, &K, &o[7], &o[8]))
        return NULL;
    if (K < 1) { PyErr_SetString(PyExc_ValueError, "top_close: K < 1"); return NULL; }
    Py_ssize_t T = buf_len(o[3], 8);
    if (T < 0) return NULL;
    Py_buffer b[9];
    const Py_ssize_t sizes[7] = {T * 32, T * K * 32, T * 8, T * 8, T * 8, T * 8, T * 8};
    static const char *names[7] = {"Q0", "TGT", "N", "B", "G", "S", "VSTEP"};
    int got = 0;
    PyObject *ret = NULL;
    for (; got < 7; got++)
        if (rbuf(o[got], &b[got], sizes[got], names[got])) goto done;
    if (get_w(o[7], T * (K - 1) * 24, &b[7], "CODES")) goto done;
    got = 8;
    if (get_w(o[8], T, &b[8], "FAIL")) goto done;
    got = 9;
    {
        const double *Q0 = b[0].buf, *TG = b[1].buf, *B = b[3].buf, *G = b[4].buf, *VS = b[6].buf;
        const long long *N = b[2].buf, *S = b[5].buf;
        long long *C = b[7].buf;
        char *F = b[8].buf;
        Py_ssize_t nfail = 0;
        for (Py_ssize_t t = 0; t < T; t++)
            if (N[t] < 0 || N[t] > K - 1) { PyErr_SetString(PyExc_ValueError, "top_close: N out of range"); goto done; }
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t t = 0; t < T; t++) {
            double q[4] = {Q0[4 * t], Q0[4 * t + 1], Q0[4 * t + 2], Q0[4 * t + 3]};
            int right = S[t] != 0;
            double I[3] = {1.0, B[t], G[t]}, vs = VS[t], sg = right ? -1.0 : 1.0;
            long long *ct = C + t * (K - 1) * 3;
            F[t] = 0;
            for (Py_ssize_t k = 0; k < 3 * (K - 1); k++) ct[k] = 0;
            for (long long k = 0; k < N[t]; k++) {
                const double *g = TG + (t * K + k + 1) * 4;
                double tk[4] = {g[0], g[1], g[2], g[3]};
                if (tk[0] * q[0] + tk[1] * q[1] + tk[2] * q[2] + tk[3] * q[3] < 0) {
                    tk[0] = -tk[0]; tk[1] = -tk[1]; tk[2] = -tk[2]; tk[3] = -tk[3];
                }
                double pn = sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3]);
                double tn = sqrt(tk[0] * tk[0] + tk[1] * tk[1] + tk[2] * tk[2] + tk[3] * tk[3]);
                quat p = {q[0] / pn, q[1] / pn, q[2] / pn, q[3] / pn};
                quat qt = {tk[0] / tn, tk[1] / tn, tk[2] / tn, tk[3] / tn};
                quat r = right ? qmul(p, qconj(qt)) : qmul(qconj(p), qt);
                double u[3], v[3], e[4];
                if (!log_id_one(r, I, tol, max_iter, u)) { F[t] = 1; nfail++; break; }
                for (int c = 0; c < 3; c++) {
                    double x = nearbyint((sg * u[c]) / vs);
                    if (x < -1073741823.0) x = -1073741823.0;
                    if (x > 1073741823.0) x = 1073741823.0;
                    ct[3 * k + c] = (long long)x;
                    v[c] = vs * x;
                }
                top_exp1(q, v, 1.0, B[t], G[t], right, e);
                double nn = sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2] + e[3] * e[3]);
                q[0] = e[0] / nn; q[1] = e[1] / nn; q[2] = e[2] / nn; q[3] = e[3] / nn;
            }
        }
        Py_END_ALLOW_THREADS
        ret = Py_BuildValue("n", nfail);
    }
done:
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    return ret;
}

/* top_chain(Q, V, N, B, G, S): keys of T tracks rebuilt in place (docs/format.md §3.5):
 * Q (T, K, 4) f64 with Q[t, 0] the first key, V (T, K - 1, 3) the segment velocities,
 * N (T,) i64 segments per track (<= K - 1); Q[t, k + 1] = e / |e|, e = EXP(Q[t, k], V[t, k]) */
static PyObject *ck_top_chain(PyObject *self, PyObject *args)
{
    PyObject *o[6];
    Py_ssize_t K;
    if (!PyArg_ParseTuple(args, "OOOOOOn", &o[0], &o[1], &o[2], &o[3], &o[4], &o[5], &K)) return NULL;
    Py_buffer b[6];
    Py_ssize_t T = buf_len(o[2], 8);
    if (T < 0) return NULL;
    int got = 0;
    PyObject *ret = NULL;
    if (K < 1) { PyErr_SetString(PyExc_ValueError, "top_chain: K < 1"); return NULL; }
    if (get_w(o[0], T * K * 32, &b[0], "Q")) return NULL;
    got = 1;
    const Py_ssize_t sizes[6] = {0, T * (K - 1) * 24, T * 8, T * 8, T * 8, T * 8};
    static const char *names[6] = {"Q", "V", "N", "B", "G", "S"};
    for (; got < 6; got++)
        if (rbuf(o[got], &b[got], sizes[got], names[got])) goto done;
    {
        double *Q = b[0].buf;
        const double *V = b[1].buf, *B = b[3].buf, *G = b[4].buf;
        const long long *N = b[2].buf, *S = b[5].buf;
        for (Py_ssize_t t = 0; t < T; t++)
            if (N[t] < 0 || N[t] > K - 1) { PyErr_SetString(PyExc_ValueError, "top_chain: N out of range"); goto done; }
        Py_BEGIN_ALLOW_THREADS
        for (Py_ssize_t t = 0; t < T; t++) {
            for (long long k = 0; k < N[t]; k++) {
                double *q = Q + (t * K + k) * 4, e[4];
                top_exp1(q, V + (t * (K - 1) + k) * 3, 1.0, B[t], G[t], S[t] != 0, e);
                double nn = sqrt(e[0] * e[0] + e[1] * e[1] + e[2] * e[2] + e[3] * e[3]);
                q[4] = e[0] / nn; q[5] = e[1] / nn; q[6] = e[2] / nn; q[7] = e[3] / nn;
            }
        }
        Py_END_ALLOW_THREADS
    }
    ret = PyLong_FromLong(0);
done:
    for (int i = 0; i < got; i++) PyBuffer_Release(&b[i]);
    return ret;
}

static PyMethodDef methods[] = {
    {"top_exp", ck_top_exp, METH_VARARGS, "top_exp(P, V, B, G, S, OUT) -> 0 (symmetric-top EXP)"},
    {"top_close", ck_top_close, METH_VARARGS,
     "top_close(Q0, TGT, N, B, G, S, VSTEP, tol, max_iter, K, CODES, FAIL) -> nfail (closed-loop codes)"},
    {"top_chain", ck_top_chain, METH_VARARGS, "top_chain(Q, V, N, B, G, S, K) -> 0 (version-3 keys)"},
    {"top_sample", ck_top_sample, METH_VARARGS,
     "top_sample(KEYS, VEL, FRAMES, START, VSTART, N, B, G, S, X, OUT) -> 0 (version-3 rotations)"},
    {"exp", ck_exp, METH_VARARGS, "exp(P, V, B, G, S, T, normalize, OUT, BAD) -> (code, nbad)"},
    {"log", ck_log, METH_VARARGS, "log(P, Q, B, G, S, tol, max_iter, normalize, V, ST) -> (code, nrejected)"},
    {"prep", ck_prep, METH_VARARGS, "prep(P, V, B, G, S, normalize, CONST) -> code"},
    {"prep_eval", ck_prep_eval, METH_VARARGS, "prep_eval(CONST, IDX, T, OUT, BAD) -> (code, nbad)"},
    {"forward", ck_forward, METH_VARARGS, "forward(PARENTS, ROT, TRA, WROT, POS) -> 0 (no scales)"},
    {"shell_points", ck_shell_points, METH_VARARGS, "shell_points(POS, WROT, SHELL, OUT) -> 0"},
    {"seg_errors", ck_seg_errors, METH_VARARGS,
     "seg_errors(PAR, KEYED, ROT0, P, LV, TA, TB, A, B, SPOS, SWROT, shell, K, limit, ERR, WORST) -> 0"},
    {"sub_sweep", ck_sub_sweep, METH_VARARGS,
     "sub_sweep(SUB, SPAR, HASP, WP, WR, ROT, A, C, PA, LV, EOUT, ECUR, TVAL, HELD, KEYS, SPOS, SWROT, shell, K, "
     "target, DROP) -> frames evaluated"},
    {"sub_errors", ck_sub_errors, METH_VARARGS,
     "sub_errors(SUB, SPAR, HASP, WP, WR, ROT, RJ, FR, TVAL, HELD, KEYS, SPOS, SWROT, shell, K, ES) -> 0"},
    {"joint_errors", ck_joint_errors, METH_VARARGS, "joint_errors(PARENTS, ROT, TRA, REF, shell, K, OUT) -> code"},
    {"_carlson", ck_carlson, METH_VARARGS, "_carlson(x, y, z, p) -> (R_F(x,y,z), R_J(x,y,z,p), K(1-p)) (tests)"},
    {NULL, NULL, 0, NULL}
};

static struct PyModuleDef moddef = {
    PyModuleDef_HEAD_INIT, "geoanim.core._ckernel",
    "Compiled kernels of geoanim.geodesic (exact exp, prepared sampling, the common log path).",
    -1, methods, NULL, NULL, NULL, NULL
};

PyMODINIT_FUNC PyInit__ckernel(void)
{
    PyObject *m = PyModule_Create(&moddef);
    if (m == NULL) return NULL;
    if (PyModule_AddIntConstant(m, "PREP_NC", (long)PREP_NC) < 0) { Py_DECREF(m); return NULL; }
    return m;
}
