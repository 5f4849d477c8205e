/*
 * guidance.h - fmu_src/mpc/guidance.py in C: the fly-by and fly-over turns, the waypoint state
 * machine, line-of-sight commands, the path ahead and the MPC state references.
 *
 * Pure C99 with libm; no globals, no allocation: a WaypointGuidance is plain data (no pointers)
 * that the caller owns and may copy. Written term by term in the order of the Python and compiled
 * with -ffp-contract=off, so that the floating-point operations are the same (tests/
 * test_native_stages.py holds the two equal). Units SI; NED world frame, angles in rad.
 *
 * The constants are those of fmu_src/mpc/guidance.py and fmu_src/mpc/settings.py (a test holds
 * each #define equal to the Python value).
 */
#ifndef UAV_GUIDANCE_H
#define UAV_GUIDANCE_H

#include <stddef.h>

/* fmu_src/mpc/settings.py MAX_WAYPOINTS. */
#define GUID_MAX_WAYPOINTS 16
/* fmu_src/mpc/guidance.py TURN_BANK_FRACTION: reference turns bank at this fraction of the bank limit. */
#define GUID_TURN_BANK_FRACTION 0.75
/* fmu_src/mpc/guidance.py FLYBY_MAX_TURN = radians(120): larger turns are flown over, rad. */
#define GUID_FLYBY_MAX_TURN 2.0943951023931953
/* fmu_src/mpc/guidance.py CRAB_MAX: largest crab angle of the heading references, rad. */
#define GUID_CRAB_MAX 0.5
/* Segments of the path ahead: an arc, a leg and an arc per waypoint, the last straight. */
#define GUID_MAX_SEGMENTS (2 * GUID_MAX_WAYPOINTS + 2)
/* Length of the state array of guidance_get_state / guidance_set_state (see there). */
#define GUID_STATE_LEN 20
/* State layout (as the Python's get_state dict): indices into the state array. */
enum {
    GUID_S_INDEX = 0,         /* index of the active waypoint, 0 .. n_wp (an integer as a double) */
    GUID_S_START = 1,         /* start of the first leg, NED, m (3) */
    GUID_S_LEG_START = 4,     /* start of the active leg, NED, m (3) */
    GUID_S_COMPLETE = 7,      /* 1.0 when the mission is complete, else 0.0 */
    GUID_S_FINAL_COURSE = 8,  /* course held after the last waypoint, rad */
    GUID_S_FINAL_Z = 9,       /* down position held after the last waypoint, m */
    GUID_S_HAS_ARC = 10,      /* 1.0 while a fly-by arc is flown (Python: arc is not None), else 0.0 */
    GUID_S_ARC_CENTRE = 11,   /* arc centre, north and east, m (2) */
    GUID_S_ARC_RADIUS = 13,   /* arc ground radius, m */
    GUID_S_ARC_DIRECTION = 14, /* +1 right turn, -1 left */
    GUID_S_ARC_EXIT = 15,     /* arc exit point, north and east, m (2) */
    GUID_S_ARC_COURSE_OUT = 17, /* outgoing leg course, rad */
    GUID_S_WIND_SPEED = 18,   /* horizontal wind the turns are sized for, m/s */
    GUID_S_N_WP = 19          /* number of waypoints the state belongs to (checked on set) */
};

/* fmu_src/mpc/guidance.py GuidanceConfig (SI units). */
typedef struct {
    double speed_cmd;         /* commanded speed, m/s (the airspeed of the turn radius) */
    double acceptance_radius; /* horizontal arrival radius of fly-over and last waypoints, m */
    double los_distance;      /* line-of-sight look-ahead distance L, m */
    double bank_turn;         /* bank of the reference turns, rad */
    double climb_angle_max;   /* largest flight-path angle of the altitude reference, rad */
    double g;                 /* gravity, m/s^2 */
    double heading_gain;      /* bandwidth of the heading reference response, 1/s (Python default 0.4) */
    double altitude_gain;     /* bandwidth of the altitude reference response, 1/s (Python default 0.08) */
    double bank_ref_max;      /* largest bank of the references, rad (Python default 1.4) */
} GuidanceConfig;

/* fmu_src/mpc/guidance.py Turn: the turn at one waypoint, horizontal geometry. */
typedef struct {
    double angle;            /* outgoing minus incoming course, wrapped to (-pi, pi]; + right, rad */
    double radius;           /* ground radius of the arc, m */
    double anticipation;     /* distance before the waypoint where the turn starts, m (0: fly-over) */
    int fly_by;              /* 1: flown by (an arc tangent to both legs), 0: over */
    double passing_distance; /* closest distance of the fly-by arc to the waypoint, m (0: fly-over) */
} GuidTurn;

/* The fly-by arc being flown (Python: WaypointGuidance.arc). */
typedef struct {
    double centre[2];  /* north, east, m */
    double radius;     /* m */
    double direction;  /* +1 right, -1 left */
    double exit[2];    /* north, east, m */
    double course_out; /* rad */
} GuidArc;

/* fmu_src/mpc/guidance.py WaypointGuidance. Configuration first (constant after guidance_init),
 * then the state that guidance_get_state / guidance_set_state carry. The Python's turn cache is
 * not kept: the turn geometry is recomputed, which gives the same numbers. */
typedef struct {
    GuidanceConfig cfg;
    int n_wp;                           /* number of waypoints, 0 .. GUID_MAX_WAYPOINTS */
    double wp[GUID_MAX_WAYPOINTS][3];   /* waypoints, NED, m */
    int fly_over[GUID_MAX_WAYPOINTS];   /* 1: flown over, 0: by */
    double resp_gain[2];                /* heading, altitude response bandwidths, 1/s */
    double resp_rate[2];                /* their rate limits: turn rate rad/s, climb rate m/s */
    double rate_max;                    /* largest reference turn rate, rad/s */
    /* state */
    int index;             /* active waypoint */
    double start[3];       /* start of the first leg, NED, m */
    double leg_start[3];   /* start of the active leg, NED, m */
    int complete;          /* the mission is complete */
    double final_course;   /* rad */
    double final_z;        /* m */
    int has_arc;           /* arc is valid */
    GuidArc arc;
    double wind_speed;     /* m/s */
} WaypointGuidance;

/* Python's math.hypot(x, y) (CPython 3.11's correctly rounded vector_norm of two coordinates). */
double py_hypot(double x, double y);

/* Wrap an angle to (-pi, pi], rad (Python's float modulo, as guidance.wrap_angle on a scalar). */
double wrap_angle(double a);

/* Ground radius V_a (V_a + |w|) / (g tan(bank)) that needs at most `bank` (rad) in a wind of
 * horizontal speed `wind_speed` at airspeed `airspeed` (m/s), gravity g (m/s^2); m. */
double turn_radius(double airspeed, double wind_speed, double bank, double g);

/* The turn at waypoint p_wp between the legs from p_prev and to p_next (north, east; m), at the
 * reference radius `radius` (m): guidance.turn_geometry. */
void turn_geometry(const double p_prev[2], const double p_wp[2], const double p_next[2], int fly_over,
                   double radius, GuidTurn *out);

/* The turn at every waypoint but the last (guidance.mission_turns): start_n (>= 2: north, east, m),
 * waypoints_n (n_wp x 3, NED, m), fly_over (n_wp; NULL: all flown by). Writes max(n_wp - 1, 0)
 * turns into out and returns that count. */
int mission_turns(const double start_n[2], const double (*waypoints_n)[3], const int *fly_over, int n_wp,
                  double radius, GuidTurn *out);

/* Closed-form response y' = clip(gain (delta - y), -rate_max, rate_max), y(0) = 0, at the k times
 * tau (s): y (k) and y_dot (k) (guidance.rate_limited_response for one response). */
void rate_limited_response(double delta, const double *tau, int k, double gain, double rate_max, double *y,
                           double *y_dot);

/* Build the guidance (WaypointGuidance.__init__): waypoints_n (n_wp x 3, NED, m), cfg, start_n (3,
 * NED, m: where the first leg starts), heading0 (rad: the course without a mission), fly_over
 * (n_wp; NULL: all flown by). Returns 0, or -1 with a message in msg (msg_size bytes, may be 0)
 * when n_wp is outside 0 .. GUID_MAX_WAYPOINTS or waypoints_n is NULL with n_wp > 0. */
int guidance_init(WaypointGuidance *g, const double (*waypoints_n)[3], int n_wp, const GuidanceConfig *cfg,
                  const double start_n[3], double heading0, const int *fly_over, char *msg, size_t msg_size);

/* Advance the mission for the position p_n (3, NED, m) in the wind wind_n (3, NED, m/s; NULL:
 * None, calm air): WaypointGuidance.update (arc exit and loss, fly-by anticipation, the skip of an
 * arc far off the leg, fly-over and last-waypoint arrival). */
/* WaypointGuidance.direct_to: where the active waypoint would be passed but farther than half a turn
 * radius from its leg: the guidance flies straight to it (1), else 0. */
int guidance_direct_to(const WaypointGuidance *g, const double p_n[3]);
void guidance_update(WaypointGuidance *g, const double p_n[3], const double *wind_n);

/* WaypointGuidance.commands at p_n (3, NED, m), v_n (3, NED velocity over ground, m/s) and heading
 * psi (rad): the heading command psi_cmd (rad, wrapped), the target down position z_target (m) and
 * the cross-track error (m, right of the path positive). Any output pointer may be NULL. */
void guidance_commands(const WaypointGuidance *g, const double p_n[3], const double v_n[3], double psi,
                       double *psi_cmd, double *z_target, double *cross_track);

/* WaypointGuidance.path_ahead at the k node times tau (s, increasing, k >= 1): p_n (3, NED, m),
 * v_n (3, NED ground velocity, m/s), wind_n (3, NED, m/s; NULL: None, the measured ground speed).
 * Writes heading_change (k, rad, unwrapped) and turn_rate (k, rad/s). Returns 1 when the fast
 * path was taken (straight beyond the horizon, or straight to the waypoint: both all zeros), else 0. */
int guidance_path_ahead(const WaypointGuidance *g, const double p_n[3], const double v_n[3], const double *tau,
                        int k, const double *wind_n, double *heading_change, double *turn_rate);

/* WaypointGuidance.references: the state references at the k nodes tau (s) into ref (k x 12,
 * row-major, the layout of plant/state.py), from x0 (12; x0[psi] the heading they start from),
 * psi_cmd (rad), z_target (m, in the frame of x0). heading_change and turn_rate (k each) are the
 * path ahead (guidance_path_ahead); both NULL: None (a straight path). speed (m/s; NULL: None, the
 * command speed_cmd) is the body-x speed reference. */
void guidance_references(const WaypointGuidance *g, const double x0[12], double psi_cmd, double z_target,
                         const double *tau, int k, const double *heading_change, const double *turn_rate,
                         const double *speed, double *ref);

/* The state (WaypointGuidance.get_state) as GUID_STATE_LEN doubles, in the GUID_S_* layout
 * (arc fields 0.0 when there is no arc). */
void guidance_get_state(const WaypointGuidance *g, double state[GUID_STATE_LEN]);

/* Restore guidance_get_state into a guidance built with the same waypoints (set_state). The state
 * is checked whole first: finite values, index within 0 .. n_wp, the flags 0 or 1, the waypoint
 * count equal to g->n_wp, an arc's radius > 0 and direction +-1. Returns 0, or -1 with the reason
 * in msg (naming the field, the value and what is allowed) and g unchanged. */
int guidance_set_state(WaypointGuidance *g, const double state[GUID_STATE_LEN], char *msg, size_t msg_size);

#endif
