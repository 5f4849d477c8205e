/*
 * fmi2_model.h - the interface between the generic FMI 2.0 co-simulation wrapper (fmi2_cs.c) and
 * one model (for example uav_plant_model.c).
 *
 * The wrapper owns everything FMI: the instance, the state machine, the variable values, the
 * checks of value references and parameter ranges, the FMU states and the logger. A model
 * owns its equations and its hidden state, and sees the variables only as the typed arrays of
 * ModelValues, indexed by the R_<name>, I_<name> and B_<name> constants of the generated
 * fmu_variables.h (written by fmu_src/export/native_build.py from fmu_src/fmi/variables.py).
 *
 * No global mutable state anywhere: every call gets the instance's own data.
 */
#ifndef FMI2_MODEL_H
#define FMI2_MODEL_H

#include <stddef.h>
#include <stdint.h>

/* FMI 2.0 status codes, as in fmi2FunctionTypes.h. */
enum { MODEL_OK = 0, MODEL_WARNING = 1, MODEL_DISCARD = 2, MODEL_ERROR = 3, MODEL_FATAL = 4 };

/* One scalar variable of the table: type 'R' Real, 'I' Integer, 'B' Boolean; causality 'p'
 * parameter, 'i' input, 'o' output; variability 'f' fixed, 't' tunable, 'd' discrete,
 * 'c' continuous. `index` is its place in the array of its type. */
typedef struct {
    const char *name;
    char type;
    char causality;
    char variability;
    int index;
    double start;
    int has_min, has_max;
    double min, max;
    const char *unit; /* "" or "1" when dimensionless: not shown in messages */
} ModelVariable;

#include "fmu_variables.h" /* MODEL_NR, MODEL_NI, MODEL_NB, model_variables[], R_/I_/B_ indices */

typedef struct {
    double r[MODEL_NR > 0 ? MODEL_NR : 1];
    int i[MODEL_NI > 0 ? MODEL_NI : 1];
    int b[MODEL_NB > 0 ? MODEL_NB : 1];
} ModelValues;

/* Where a model's messages go: the wrapper's logger of this instance (category by status). */
typedef struct {
    void (*log)(void *context, int status, const char *text);
    void *context;
} ModelLog;

/* A message through a ModelLog, formatted by the model (never by the host). */
void model_log(const ModelLog *log, int status, const char *fmt, ...)
#if defined(__GNUC__)
    __attribute__((format(printf, 3, 4)))
#endif
    ;

/* Messages give floats as Python's repr() does (pyrepr.h), so that they read as the pythonfmu
 * FMUs' do. */
#include "pyrepr.h"

/* --- what each model implements -------------------------------------------------------------
 * Model is the model's own struct (declared in its header, which fmu_model.h names), plain
 * data without pointers, so that the wrapper can copy it.
 *
 * model_initialise: build the model from the parameter values (already range-checked by the
 *   wrapper) and set the initial outputs. Returns MODEL_OK, or MODEL_ERROR after logging each
 *   problem (the instance then stays uninitialised).
 * model_step: advance from t by h (h >= 0, already checked), reading the inputs and writing
 *   the outputs; MODEL_OK or MODEL_WARNING, MODEL_ERROR (logged) when the step cannot be taken
 *   (the instance can be restored or reset), MODEL_FATAL only when the model's own data can no
 *   longer be trusted (every later call but fmi2FreeInstance is then refused).
 * Hidden state, for the FMU states: MODEL_HIDDEN_REALS doubles and MODEL_HIDDEN_WORDS 64-bit
 *   words (fmu_model.h). model_get_hidden writes them; model_set_hidden rebuilds the model from
 *   `values` (the state's parameter values) and the hidden words, checking them whole, into
 *   `out`; on a problem it returns MODEL_ERROR with the reason in `why` and leaves `out` as
 *   it may be (the wrapper discards it). */
#include "fmu_model.h"

int model_initialise(Model *m, ModelValues *v, const ModelLog *log);
int model_step(Model *m, ModelValues *v, double t, double h, const ModelLog *log);
void model_get_hidden(const Model *m, double *reals, uint64_t *words);
int model_set_hidden(Model *out, const ModelValues *values, const double *reals, const uint64_t *words, char *why,
                     size_t why_size);

#endif
