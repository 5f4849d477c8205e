/*
 * numpy_random.h - numpy's random numbers, bit for bit, for the native plant's turbulence:
 * numpy.random.Generator(numpy.random.PCG64(seed)).standard_normal, as plant/turbulence.py draws.
 *
 *   - SeedSequence(seed).generate_state(4, uint64) for an integer seed below 2^32 (numpy's
 *     documented hash mixing), then PCG64's set-seed (state and increment from those words);
 *   - PCG64: the 128-bit LCG with the XSL-RR output, in portable 64-bit arithmetic (no
 *     __int128, so that the source FMU compiles with MSVC too);
 *   - standard_normal: numpy's 256-layer ziggurat, with numpy's own tables (numpy_ziggurat.h,
 *     taken by the build from the installed numpy's libnpyrandom.a).
 *
 * tests/test_native_plant.py holds seeds, states and millions of draws equal to numpy's.
 */
#ifndef NUMPY_RANDOM_H
#define NUMPY_RANDOM_H

#include <stdint.h>

typedef struct {
    uint64_t state_hi, state_lo, inc_hi, inc_lo;
    uint64_t has_uint32, uinteger; /* numpy's buffered 32-bit half; kept for the state, unused here */
} Pcg64;

/* PCG64(SeedSequence(seed)) for 0 <= seed < 2^32. */
void pcg64_seed(Pcg64 *g, uint32_t seed);
uint64_t pcg64_next64(Pcg64 *g);
/* (next64 >> 11) / 2^53. */
double pcg64_next_double(Pcg64 *g);
/* Generator.standard_normal() of numpy. */
double numpy_standard_normal(Pcg64 *g);

#endif
