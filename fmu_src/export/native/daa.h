/*
 * daa.h - the remain-well-clear stage in C: fmu_src/mpc/daa.py DaaStage over the resolution layer of
 * fmu_src/mpc/resolution.py (resolve, ResolutionState), the bands of fmu_src/mpc/bands.py
 * (compute_bands, crosses_ahead), the classification of fmu_src/mpc/encounter.py (geometry_class,
 * role) and the straight-line windows of the DO-365 well-clear volume.
 *
 * Pure C99 with libm; compiled with -ffp-contract=off, the floating-point operations of the Python in
 * its order (tests/test_native_stages.py holds the two equal). The stage is plain data (it may be
 * copied by value); one sample allocates its scratch (the bands' lines) with malloc and frees it.
 * Units SI, NED, rad.
 */
#ifndef UAV_DAA_H
#define UAV_DAA_H

#include <stddef.h>

/* fmu_src/mpc/daa.py TRAFFIC_SPEED_MIN: a sphere slot moving faster than this is traffic, m/s. */
#define DAA_TRAFFIC_SPEED_MIN 1.0
/* fmu_src/mpc/bands.py _A_MIN, (m/s)^2, and _VZ_MIN, m/s: relative motions taken as zero. */
#define DAA_A_MIN 1e-12
#define DAA_VZ_MIN 1e-9
/* fmu_src/mpc/resolution.py RECOVERY_TIE: recovery regain times (s) and changes (grid steps) this close tie. */
#define DAA_RECOVERY_TIE 1e-6
/* The most intruders one sample takes (fmu_src/mpc/slots.py MAX_OBSTACLES). */
#define DAA_MAX_INTRUDERS 8
/* Bytes of the stage's message (a skipped sample names every intruder's position). */
#define DAA_MSG 1024

/* fmu_src/mpc/tracks.py: the traffic tracks' association gate (m, m/s^2), longest gap (s), rate filter (s),
 * slowest horizontal speed with a track angle (m/s), smallest reported track rate (rad/s, 1 deg/s); the
 * floats per track in the state (TrafficTracks.get_state). */
#define DAA_TRK_GATE_MIN 50.0
#define DAA_TRK_GATE_ACCEL 30.0
#define DAA_TRK_MAX_GAP 2.0
#define DAA_TRK_RATE_TAU 1.0
#define DAA_TRK_SPEED_MIN 1.0
#define DAA_TRK_TURN_RATE_MIN 0.017453292519943295
#define DAA_TRK_FIELDS 10
/* fmu_src/mpc/resolution.py GAVE_WAY_COURSE_CHANGE: a course change that counts as giving way, rad (10 deg). */
#define DAA_GAVE_WAY_COURSE_CHANGE 0.17453292519943295

/* fmu_src/mpc/resolution.py ResolutionKind, fmu_src/mpc/encounter.py EncounterClass and OwnshipRole. */
enum { DAA_KIND_NONE = 0, DAA_KIND_HEADING = 1, DAA_KIND_VERTICAL = 2, DAA_KIND_SPEED = 3 };
enum {
    DAA_CLASS_NO_CONFLICT = 0,
    DAA_CLASS_HEAD_ON = 1,
    DAA_CLASS_CONVERGING_RIGHT = 2,
    DAA_CLASS_CONVERGING_LEFT = 3,
    DAA_CLASS_OVERTAKING = 4,
    DAA_CLASS_OVERTAKEN = 5
};
enum { DAA_ROLE_NONE = 0, DAA_ROLE_STAND_ON = 1, DAA_ROLE_GIVE_WAY = 2, DAA_ROLE_TURN_RIGHT = 3 };

/* The hidden state (DaaStage.get_state) as doubles: the ResolutionState array, then the held class. */
enum {
    DAA_S_ACTIVE = 0,
    DAA_S_KIND,
    DAA_S_SENSE,
    DAA_S_VALUE,
    DAA_S_CLEARING,
    DAA_S_CLEAR_SINCE,
    DAA_S_HELD_HAS, /* 1: a conflict is in progress and its class and role are held */
    DAA_S_HELD_CLASS,
    DAA_S_HELD_ROLE,
    DAA_S_TRK_COUNT, /* the traffic tracks (TrafficTracks.get_state): their count, the time of the sample */
    DAA_S_TRK_T,
    DAA_S_TRK, /* DAA_MAX_INTRUDERS x DAA_TRK_FIELDS: s (3), v (3), rate, has rate, first course, has it */
    DAA_STATE_LEN = DAA_S_TRK + DAA_MAX_INTRUDERS * DAA_TRK_FIELDS
};

/* Everything the layer is configured with (DaaStage.__init__: the WellClearVolume, NmacVolume,
 * BandSettings, OwnshipPerformance, RulesOfTheAir and ResolutionSettings it builds), flattened. */
typedef struct {
    /* WellClearVolume: m, m, s, m, s */
    double dmod, hmd, tau_mod, z_thr, t_coa;
    /* NmacVolume: m */
    double nmac_horizontal, nmac_vertical;
    /* BandSettings: s, m/s, m/s, s; n_tracks */
    double look_ahead, vs_step, gs_step, piece_dt;
    int n_tracks;
    /* OwnshipPerformance: rad, m/s, m/s, m/s^2, m/s, m/s, m/s^2, s, m, m, m/s^2 */
    double bank, climb_rate_max, descent_rate_max, vertical_accel, speed_min, speed_max, accel, latency;
    double altitude_min, altitude_max, g;
    /* RulesOfTheAir: rad */
    double head_on_band, overtaking_sector;
    /* ResolutionSettings: the kinds in their order (n_priority of them), rad, s, s, steps, m/s, s, - */
    int priority[3], n_priority;
    double max_track_change, stand_on_time, clear_hold;
    int edge_margin;
    double crossing_rate, recovery_hysteresis, clear_miss_factor;
} DaaConfig;

/* One traffic track (tracks.py TrafficTracks, one row): the position relative to the ownship (NED, m), the
 * velocity (NED, m/s), the filtered track rate (rad/s) and the first course (rad), each with its flag. */
typedef struct {
    double s[3], v[3], rate, course0;
    int has_rate, has_course0;
} DaaTrack;

/* The traffic of the last sample taken (TrafficTracks): n tracks at time t (s). */
typedef struct {
    int n;
    double t;
    DaaTrack trk[DAA_MAX_INTRUDERS];
} DaaTracks;

typedef struct {
    DaaConfig cfg;
    int enabled, speed_air;
    DaaTracks tracks;
    /* ResolutionState */
    int active, kind, sense, clearing;
    double value, clear_since;
    /* the (class, role) of the conflict in progress */
    int has_held, held_class, held_role;
} DaaStage;

/* DaaCommands: the guidance's commands after the resolution, and the report. */
typedef struct {
    double psi_cmd, z_target; /* rad; NED down position, m */
    int has_speed;            /* speed holds a speed reference (else None: the mission's) */
    double speed;             /* m/s: airspeed in airspeed mode, else ground speed */
    int straight;             /* a heading resolution: the references hold psi_cmd */
    int conflict;
    double time_to_lowc; /* s, capped at the look-ahead */
    int kind, encounter_class, ownship_role;
    int has_message;
    char message[DAA_MSG];
} DaaCommands;

/* DaaStage(settings, limits, speed_cmd, speed_air, g) with the layer's configuration cfg; no
 * resolution in progress. */
void daa_init(DaaStage *s, const DaaConfig *cfg, int enabled, int speed_air);
/* Forget the resolution in progress and the held class (DaaStage.reset). */
void daa_reset(DaaStage *s);

/* DaaStage.step at time t (s): v_n (3, NED ground velocity, m/s), psi (heading, rad), the guidance's
 * psi_cmd (rad) and z_target (NED, m), p_n_z (the aircraft's NED down position, m), the n usable
 * obstacles of this sample (obs_p: n x 3 positions relative to the aircraft, NED, m; obs_v: n x 3
 * velocities, NED, m/s; cylinder: n flags), wind_n (3, NED, m/s; NULL: None, calm air). A non-finite
 * input skips the resolution (the mission's commands, a message); so does a failed allocation. */
void daa_step(DaaStage *s, double t, const double v_n[3], double psi, double psi_cmd, double z_target, double p_n_z,
              int n, const double *obs_p, const double *obs_v, const int *cylinder, const double *wind_n,
              DaaCommands *out);

/* The hidden state (DAA_S_* layout), and its restore, checked whole first (0, or -1 with the reason
 * naming the field, the value and what is allowed; s unchanged then). */
void daa_get_state(const DaaStage *s, double state[DAA_STATE_LEN]);
int daa_set_state(DaaStage *s, const double state[DAA_STATE_LEN], char *why, size_t why_size);

#endif
