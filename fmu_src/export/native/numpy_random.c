/* numpy_random.c - see numpy_random.h. */
#include "numpy_random.h"

#include <math.h>

#include "numpy_ziggurat.h" /* numpy_ki[256], numpy_wi[256], numpy_fi[256], NUMPY_ZIGGURAT_R, _INV_R */

/* --- SeedSequence (numpy/random/bit_generator.pyx) ----------------------------------------- */

#define INIT_A 0x43b0d7e5u
#define MULT_A 0x931e8875u
#define INIT_B 0x8b51f9ddu
#define MULT_B 0x58f38dedu
#define MIX_MULT_L 0xca01f9ddu
#define MIX_MULT_R 0x4973f715u
#define XSHIFT 16
#define POOL 4

static uint32_t hashmix(uint32_t value, uint32_t *hash_const)
{
    value ^= *hash_const;
    *hash_const *= MULT_A;
    value *= *hash_const;
    value ^= value >> XSHIFT;
    return value;
}

static uint32_t mix(uint32_t x, uint32_t y)
{
    uint32_t result = MIX_MULT_L * x - MIX_MULT_R * y;
    result ^= result >> XSHIFT;
    return result;
}

/* SeedSequence(seed).generate_state(4, uint64): the entropy is the one 32-bit word `seed`. */
static void seed_sequence(uint32_t seed, uint64_t out[4])
{
    uint32_t pool[POOL], hash_const = INIT_A;
    for (int i = 0; i < POOL; ++i) pool[i] = hashmix(i == 0 ? seed : 0u, &hash_const);
    for (int src = 0; src < POOL; ++src)
        for (int dst = 0; dst < POOL; ++dst)
            if (src != dst) pool[dst] = mix(pool[dst], hashmix(pool[src], &hash_const));
    uint32_t words[8];
    hash_const = INIT_B;
    for (int i = 0; i < 8; ++i) {
        uint32_t v = pool[i % POOL];
        v ^= hash_const;
        hash_const *= MULT_B;
        v *= hash_const;
        v ^= v >> XSHIFT;
        words[i] = v;
    }
    for (int i = 0; i < 4; ++i) out[i] = (uint64_t)words[2 * i] | ((uint64_t)words[2 * i + 1] << 32);
}

/* --- PCG64 (XSL-RR 128/64) ------------------------------------------------------------------ */

#define MULT_HI 0x2360ED051FC65DA4ull
#define MULT_LO 0x4385DF649FCCF645ull

/* The full 128-bit product of two 64-bit words. */
static void mul64(uint64_t a, uint64_t b, uint64_t *hi, uint64_t *lo)
{
    uint64_t a0 = a & 0xFFFFFFFFull, a1 = a >> 32, b0 = b & 0xFFFFFFFFull, b1 = b >> 32;
    uint64_t p00 = a0 * b0, p01 = a0 * b1, p10 = a1 * b0, p11 = a1 * b1;
    uint64_t mid = (p00 >> 32) + (p01 & 0xFFFFFFFFull) + (p10 & 0xFFFFFFFFull);
    *lo = (mid << 32) | (p00 & 0xFFFFFFFFull);
    *hi = p11 + (p01 >> 32) + (p10 >> 32) + (mid >> 32);
}

/* state = state * MULT + inc, mod 2^128. */
static void step(Pcg64 *g)
{
    uint64_t hi, lo;
    mul64(g->state_lo, MULT_LO, &hi, &lo);
    hi += g->state_hi * MULT_LO + g->state_lo * MULT_HI;
    uint64_t new_lo = lo + g->inc_lo;
    hi += g->inc_hi + (new_lo < lo);
    g->state_hi = hi;
    g->state_lo = new_lo;
}

void pcg64_seed(Pcg64 *g, uint32_t seed)
{
    uint64_t v[4];
    seed_sequence(seed, v);
    /* pcg64_set_seed: initstate = (v[0] << 64) | v[1], initseq = (v[2] << 64) | v[3]; srandom. */
    g->state_hi = g->state_lo = 0;
    g->inc_hi = (v[2] << 1) | (v[3] >> 63);
    g->inc_lo = (v[3] << 1) | 1u;
    step(g);
    uint64_t lo = g->state_lo + v[1];
    g->state_hi += v[0] + (lo < g->state_lo);
    g->state_lo = lo;
    step(g);
    g->has_uint32 = 0;
    g->uinteger = 0;
}

uint64_t pcg64_next64(Pcg64 *g)
{
    step(g);
    uint64_t x = g->state_hi ^ g->state_lo;
    unsigned rot = (unsigned)(g->state_hi >> 58);
    return (x >> rot) | (x << ((64u - rot) & 63u));
}

double pcg64_next_double(Pcg64 *g) { return (double)(pcg64_next64(g) >> 11) * (1.0 / 9007199254740992.0); }

/* --- the ziggurat (numpy/random/src/distributions/distributions.c, random_standard_normal) ---- */

double numpy_standard_normal(Pcg64 *g)
{
    for (;;) {
        uint64_t r = pcg64_next64(g);
        int idx = (int)(r & 0xff);
        r >>= 8;
        int sign = (int)(r & 0x1);
        uint64_t rabs = (r >> 1) & 0x000fffffffffffffull;
        double x = (double)rabs * numpy_wi[idx];
        if (sign) x = -x;
        if (rabs < numpy_ki[idx]) return x;
        if (idx == 0) { /* the tail beyond r */
            for (;;) {
                double xx = -NUMPY_ZIGGURAT_INV_R * log1p(-pcg64_next_double(g));
                double yy = -log1p(-pcg64_next_double(g));
                if (yy + yy > xx * xx)
                    return ((rabs >> 8) & 0x1) ? -(NUMPY_ZIGGURAT_R + xx) : NUMPY_ZIGGURAT_R + xx;
            }
        }
        if ((numpy_fi[idx - 1] - numpy_fi[idx]) * pcg64_next_double(g) + numpy_fi[idx] < exp(-0.5 * x * x)) return x;
    }
}
