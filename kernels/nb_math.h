/* Fast math of nightbake.h, written once for scalars and for 8-lane vectors: nightbake.h includes
 * this file once per type, with NB_T (float or float8) and NB_IT (int or int8) defined; this file
 * undefines them. Branch-free (select), so the vector versions need no lane loops. */

#define NB_CAT_(a, b) a##b
#define NB_CAT(a, b) NB_CAT_(a, b)
#define NB_AS_T NB_CAT(as_, NB_T)
#define NB_AS_IT NB_CAT(as_, NB_IT)
#define NB_TO_T NB_CAT(convert_, NB_T)
#define NB_TO_IT NB_CAT(convert_, NB_IT)

inline NB_T __attribute__((overloadable)) nb_atan2(NB_T y, NB_T x) {
    /* Cephes atanf after reduction to [0, 1] and to |t| <= tan(pi/8) */
    NB_T ax = fabs(x), ay = fabs(y);
    NB_T a = fmin(ax, ay) / fmax(fmax(ax, ay), (NB_T)(ATAN_EPS));
    NB_IT big = isgreater(a, (NB_T)(0.41421356237f));
    NB_T t = select(a, (a - 1.0f) / (a + 1.0f), big);
    NB_T z = t * t;
    NB_T p = (((8.05374449538e-2f * z - 1.38776856032e-1f) * z + 1.99777106478e-1f) * z
              - 3.33329491539e-1f) * z * t + t;
    NB_T r = select((NB_T)(0.0f), (NB_T)(0.78539816339f), big) + p;
    r = select(r, 1.57079632679f - r, isgreater(ay, ax));
    r = select(r, NB_PI - r, isless(x, (NB_T)(0.0f)));
    return select(r, -r, isless(y, (NB_T)(0.0f)));
}

inline NB_T __attribute__((overloadable)) nb_log2(NB_T x) { /* x > 0, normal */
    NB_IT i = NB_AS_IT(x);
    NB_IT e = ((i >> 23) & 0xff) - 127;
    NB_T m = NB_AS_T((i & 0x007fffff) | 0x3f800000); /* [1, 2) */
    NB_IT hi = isgreater(m, (NB_T)(1.41421356f));
    m = select(m, m * 0.5f, hi);
    e = select(e, e + 1, hi);
    NB_T f = m - 1.0f, s = f / (2.0f + f), s2 = s * s; /* ln m = 2 atanh s */
    NB_T l = s * (2.0f + s2 * (0.666666667f + s2 * (0.4f + s2 * (0.285714286f + s2 * 0.222222222f))));
    return NB_TO_T(e) + l * 1.44269504089f;
}

inline NB_T __attribute__((overloadable)) nb_exp2(NB_T x) {
    x = clamp(x, -126.0f, 126.0f);
    NB_T fl = floor(x), g = (x - fl) * 0.69314718056f;
    NB_T p = 1.0f + g * (1.0f + g * (0.5f + g * (0.166666667f + g * (0.0416666667f + g * (0.00833333333f
             + g * (0.00138888889f + g * 0.000198412698f))))));
    return p * NB_AS_T((NB_TO_IT(fl) + 127) << 23);
}

inline NB_T __attribute__((overloadable)) nb_pow_pos(NB_T c, NB_T n) { /* c^n for c > 0 */
    return nb_exp2(n * nb_log2(c));
}

#undef NB_AS_T
#undef NB_AS_IT
#undef NB_TO_T
#undef NB_TO_IT
#undef NB_T
#undef NB_IT
