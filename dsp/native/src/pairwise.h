/* numpy's pairwise summation (pairwise_sum of numpy's umath loops), for the kernels whose
 * sums must be numpy's to the bit: fewer than 8 scalars summed in order from -0.0; up to 128
 * scalars (PW_BLOCKSIZE) with 8 accumulators combined as ((r0 + r1) + (r2 + r3)) + ((r4 + r5)
 * + (r6 + r7)) for a real array, or (r0 + r2) + (r4 + r6) and (r1 + r3) + (r5 + r7) for the
 * interleaved re/im of a complex one, then the remainder in order; longer arrays split at
 * half rounded down to a multiple of 8 scalars. Build with -ffp-contract=off.
 */
#ifndef PAIRWISE_H
#define PAIRWISE_H

#include <stdint.h>

/* T NAME(const T *a, int64_t n): np.sum of n reals of type T, accumulated in T */
#define DEFINE_PAIRWISE_REAL(NAME, T)                                                       \
    static T NAME(const T *a, int64_t n)                                                    \
    {                                                                                       \
        if (n < 8) {                                                                        \
            T s = (T)-0.0;                                                                  \
            for (int64_t i = 0; i < n; i++)                                                 \
                s += a[i];                                                                  \
            return s;                                                                       \
        }                                                                                   \
        if (n <= 128) {                                                                     \
            T r[8];                                                                         \
            int64_t i;                                                                      \
            for (int j = 0; j < 8; j++)                                                     \
                r[j] = a[j];                                                                \
            for (i = 8; i < n - (n % 8); i += 8)                                            \
                for (int j = 0; j < 8; j++)                                                 \
                    r[j] += a[i + j];                                                       \
            T s = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));        \
            for (; i < n; i++)                                                              \
                s += a[i];                                                                  \
            return s;                                                                       \
        }                                                                                   \
        int64_t n2 = n / 2;                                                                 \
        n2 -= n2 % 8;                                                                       \
        return NAME(a, n2) + NAME(a + n2, n - n2);                                          \
    }

/* void NAME(const T *a, int64_t count, ACC *rr, ACC *ri): np.sum of count complex values
 * (a: interleaved re/im, element i at a[2 i]) into (*rr, *ri), the loaded values converted to
 * and summed in ACC (double for a complex64 array summed as complex128) */
#define DEFINE_PAIRWISE_COMPLEX(NAME, T, ACC)                                               \
    static void NAME(const T *a, int64_t count, ACC *rr, ACC *ri)                           \
    {                                                                                       \
        int64_t nf = 2 * count;                                                             \
        if (nf < 8) {                                                                       \
            ACC sr = (ACC)-0.0, si = (ACC)-0.0;                                             \
            for (int64_t i = 0; i < nf; i += 2) {                                           \
                sr += (ACC)a[i];                                                            \
                si += (ACC)a[i + 1];                                                        \
            }                                                                               \
            *rr = sr;                                                                       \
            *ri = si;                                                                       \
            return;                                                                         \
        }                                                                                   \
        if (nf <= 128) {                                                                    \
            ACC r[8];                                                                       \
            int64_t i;                                                                      \
            for (int j = 0; j < 8; j++)                                                     \
                r[j] = (ACC)a[j];                                                           \
            for (i = 8; i < nf - (nf % 8); i += 8)                                          \
                for (int j = 0; j < 8; j++)                                                 \
                    r[j] += (ACC)a[i + j];                                                  \
            ACC sr = (r[0] + r[2]) + (r[4] + r[6]), si = (r[1] + r[3]) + (r[5] + r[7]);     \
            for (; i < nf; i += 2) {                                                        \
                sr += (ACC)a[i];                                                            \
                si += (ACC)a[i + 1];                                                        \
            }                                                                               \
            *rr = sr;                                                                       \
            *ri = si;                                                                       \
            return;                                                                         \
        }                                                                                   \
        int64_t n2 = nf / 2;                                                                \
        n2 -= n2 % 8;                                                                       \
        ACC ar, ai, br, bi;                                                                 \
        NAME(a, n2 / 2, &ar, &ai);                                                          \
        NAME(a + n2, count - n2 / 2, &br, &bi);                                             \
        *rr = ar + br;                                                                      \
        *ri = ai + bi;                                                                      \
    }

#endif
