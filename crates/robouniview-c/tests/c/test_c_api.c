/* The C API end to end, built by CMake against the installed package (scripts/test-c.sh):
 *
 *   test_c_api WEIGHTS EPISODE.bin [--quick | --bench STEPS]
 *
 * 1. Failed loads (NULL arguments, a missing file, a malformed file, bad options, an adapter
 *    that does not exist) and calls on the NULL handle they leave.
 * 2. One load (3 robot slots, batches of 2), then the committed tiny episode replayed through
 *    rv_policy_step (robot 0) against the fixture's actions (rel 1e-4, gripper exact), timing
 *    what the C API adds to the runtime's step.
 * 3. Hostile calls on the loaded policy: NULL for every pointer, zero and overflowing sizes and
 *    strides, a stride shorter than a row, bad calibrations and robot states, non-UTF-8 and
 *    over-long instructions, robot ids that are not slots: each a status and a message naming
 *    the argument, the action zeroed and the history unchanged.
 * 4. Valid but unusual inputs: strided images (copied; the same action bit for bit), a long
 *    instruction (truncated, a warning), an empty one (a warning).
 * 5. Two threads stepping the same policy at once (robots 1 and 2, rv_policy_step_robot and
 *    rv_policy_step_batch), each matching the fixture, each with its own error messages.
 * 6. The episode through rv_policy_step_batch, robots 1 and 2 in one batch, and a batch with
 *    failing entries.
 * --quick (the AddressSanitizer run) skips 5 and 6. --bench STEPS only times STEPS steady-state
 * steps (wall time around rv_policy_step minus the runtime's latency_ms; the Rust side of the
 * comparison is examples/rust_step_overhead.rs).
 * Exit status 0 when every check passes. */
#include <dlfcn.h>
#include <pthread.h>
#include <stdarg.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "episode.h"
#include "robouniview.h"

static int failures = 0;

static void fail(const char *fmt, ...) {
    va_list ap;
    va_start(ap, fmt);
    fprintf(stderr, "FAIL ");
    vfprintf(stderr, fmt, ap);
    fprintf(stderr, "\n");
    va_end(ap);
    ++failures;
}

/* `got` is `want` and this thread's last error mentions `needle` (NULL: any message; "" when
 * `want` is RV_OK). */
static void expect(const char *what, rv_status got, rv_status want, const char *needle) {
    const char *msg = rv_last_error_message();
    if (got != want) {
        fail("%s: status %s, expected %s (message: %s)", what, rv_status_name(got), rv_status_name(want), msg);
    } else if (want == RV_OK && msg[0] != '\0') {
        fail("%s: RV_OK but the last error is %s", what, msg);
    } else if (want != RV_OK && (msg[0] == '\0' || (needle && !strstr(msg, needle)))) {
        fail("%s: message \"%s\" does not name \"%s\"", what, msg, needle ? needle : "(anything)");
    }
}

static double now_ms(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return t.tv_sec * 1e3 + t.tv_nsec / 1e6;
}

static int cmp_double(const void *a, const void *b) {
    double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}

static int action_is_zero(const rv_action *a) {
    rv_action z;
    memset(&z, 0, sizeof z);
    return memcmp(a, &z, sizeof z) == 0;
}

static size_t steps_of(rv_policy *p, size_t robot) {
    size_t n = 12345;
    if (rv_policy_robot_steps(p, robot, &n) != RV_OK) fail("rv_policy_robot_steps(%zu): %s", robot, rv_last_error_message());
    return n;
}

static ep_episode episode;
static const char *weights_path;

/* ---- 1. failed loads --------------------------------------------------------------------- */

static void failed_loads(const char *episode_path) {
    rv_policy *p = (rv_policy *)(uintptr_t)1; /* must be set to NULL */
    rv_load_options o = rv_load_options_default();
    rv_action a;
    rv_observation obs = ep_observation(&episode.step[0]);

    expect("load(NULL options)", rv_policy_load(NULL, &p), RV_INVALID_ARGUMENT, "options");
    if (p != NULL) fail("a failed load left *out non-NULL");
    expect("load(NULL out)", rv_policy_load(&o, NULL), RV_INVALID_ARGUMENT, "out");
    expect("load(NULL weights)", rv_policy_load(&o, &p), RV_INVALID_ARGUMENT, "options.weights");
    o.weights = "/nonexistent/robouniview-weights.safetensors";
    expect("load(missing file)", rv_policy_load(&o, &p), RV_FILE, "/nonexistent/robouniview-weights.safetensors");
    o.weights = "bad-\xff\xfe-path";
    expect("load(non-UTF-8 path)", rv_policy_load(&o, &p), RV_INVALID_ARGUMENT, "options.weights");
    o.weights = episode_path; /* not a safetensors file */
    expect("load(malformed file)", rv_policy_load(&o, &p), RV_FORMAT, episode_path);
    o.weights = weights_path;
    o.tokenizer = "/nonexistent/tokenizer.json";
    expect("load(missing tokenizer)", rv_policy_load(&o, &p), RV_FILE, "/nonexistent/tokenizer.json");
    o.tokenizer = NULL;
    o.backend = 77;
    expect("load(bad backend)", rv_policy_load(&o, &p), RV_INVALID_ARGUMENT, "options.backend");
    o.backend = RV_BACKEND_AUTO;
    o.max_robots = RV_MAX_ROBOTS + 1;
    expect("load(max_robots)", rv_policy_load(&o, &p), RV_INVALID_ARGUMENT, "options.max_robots");
    o.max_robots = 1;
    o.max_batch = (size_t)-1;
    expect("load(max_batch)", rv_policy_load(&o, &p), RV_INVALID_ARGUMENT, "options.max_batch");
    o.max_batch = 1;
    o.adapter = "no-such-adapter-anywhere";
    expect("load(no adapter)", rv_policy_load(&o, &p), RV_NO_DEVICE, "no-such-adapter-anywhere");
    if (p != NULL) fail("a failed load left *out non-NULL");

    /* Steps after a failed load: the handle is NULL. */
    expect("step(NULL policy)", rv_policy_step(p, &obs, &a), RV_INVALID_ARGUMENT, "policy");
    if (!action_is_zero(&a)) fail("step(NULL policy) left a non-zero action");
    expect("step_robot(NULL policy)", rv_policy_step_robot(p, 0, &obs, &a), RV_INVALID_ARGUMENT, "policy");
    expect("reset(NULL policy)", rv_policy_reset(p), RV_INVALID_ARGUMENT, "policy");
    expect("reset_robot(NULL policy)", rv_policy_reset_robot(p, 0), RV_INVALID_ARGUMENT, "policy");
    {
        rv_policy_info info;
        size_t n;
        const char *w;
        rv_batch_entry e;
        rv_status st;
        e.robot = 0;
        e.observation = obs;
        expect("get_info(NULL policy)", rv_policy_get_info(p, &info), RV_INVALID_ARGUMENT, "policy");
        expect("robot_steps(NULL policy)", rv_policy_robot_steps(p, 0, &n), RV_INVALID_ARGUMENT, "policy");
        expect("warning(NULL policy)", rv_policy_warning(p, 0, 0, &w), RV_INVALID_ARGUMENT, "policy");
        expect("load_warning(NULL policy)", rv_policy_load_warning(p, 0, &w), RV_INVALID_ARGUMENT, "policy");
        expect("step_batch(NULL policy)", rv_policy_step_batch(p, &e, 1, &a, &st), RV_INVALID_ARGUMENT, "policy");
    }
    rv_policy_free(NULL); /* ignored */
    if (strcmp(rv_status_name(RV_OK), "RV_OK") || strcmp(rv_status_name(RV_INTERNAL), "RV_INTERNAL") ||
        strcmp(rv_status_name(-1), "RV_UNKNOWN_STATUS") || strcmp(rv_status_name(999), "RV_UNKNOWN_STATUS"))
        fail("rv_status_name");
    {
        rv_camera c;
        double three[3] = {0, 0, 1};
        expect("camera_calvin_static(NULL)", rv_camera_calvin_static(NULL), RV_INVALID_ARGUMENT, "out");
        expect("camera_from_calvin(NULL)", rv_camera_from_calvin(NULL, 10, 200, 200, &c), RV_INVALID_ARGUMENT,
               "view_matrix");
        expect("camera_look_at(NULL up)", rv_camera_look_at(three, three, NULL, 10, 200, 200, &c),
               RV_INVALID_ARGUMENT, "up");
        expect("camera_look_at(eye = target)", rv_camera_look_at(three, three, three, 10, 200, 200, &c),
               RV_INVALID_ARGUMENT, "camera");
        expect("camera_calvin_static", rv_camera_calvin_static(&c), RV_OK, NULL);
        if (c.width != 200 || c.height != 200 || c.extrinsic[15] != 1.0) fail("rv_camera_calvin_static values");
    }
}

/* ---- 2. the episode through rv_policy_step ------------------------------------------------ */

static rv_action first_action; /* robot 0's step 0, for the strided-image check */

static void replay_robot0(rv_policy *p) {
    double worst = 0;
    double overhead_us[1024];
    uint32_t n = 0;
    int truncated_warning = 0;
    for (uint32_t s = 0; s < episode.steps; ++s) {
        const ep_step *st = &episode.step[s];
        rv_observation obs = ep_observation(st);
        rv_action a;
        double t0, t1;
        rv_status status;
        if (st->reset) expect("reset", rv_policy_reset(p), RV_OK, NULL);
        t0 = now_ms();
        status = rv_policy_step(p, &obs, &a);
        t1 = now_ms();
        expect("step", status, RV_OK, NULL);
        if (status != RV_OK) continue;
        if (n < 1024) overhead_us[n++] = ((t1 - t0) - a.latency_ms) * 1e3;
        failures += ep_check("rv_policy_step", s, st, a.arm, a.gripper, a.gripper_prob, &worst);
        if (s == 0) first_action = a;
        for (size_t w = 0; w < a.warning_count; ++w) {
            const char *text = NULL;
            expect("warning", rv_policy_warning(p, 0, w, &text), RV_OK, NULL);
            if (text && strstr(text, "truncated")) truncated_warning = 1;
        }
    }
    if (!truncated_warning) fail("no step warned of the truncated 45-token instruction (step 8)");
    if (steps_of(p, 0) != 5) fail("robot 0 has %zu steps since its reset, expected 5", steps_of(p, 0));
    qsort(overhead_us, n, sizeof(double), cmp_double);
    printf("episode through rv_policy_step: %u steps, worst rel %.3e (tolerance %.0e), gripper decisions exact\n",
           episode.steps, worst, EP_REL_TOL);
    if (n)
        printf("C API overhead per step (wall time around rv_policy_step - rv_action.latency_ms): median %.1f us, "
               "min %.1f us, max %.1f us over %u steps\n",
               overhead_us[n / 2], overhead_us[0], overhead_us[n - 1], n);
}

/* ---- 3. hostile calls on a loaded policy ------------------------------------------------ */

typedef struct hostile_case {
    const char *name;
    rv_observation obs;
    rv_status want;
    const char *needle;
} hostile_case;

static void hostile(rv_policy *p) {
    const ep_step *st = &episode.step[0];
    const rv_observation good = ep_observation(st);
    rv_camera nan_calib = st->calib[0], small_calib = st->calib[0], bad_rot = st->calib[1];
    float nan_obs[15];
    static char long_text[RV_MAX_INSTRUCTION_BYTES + 1];
    static const char not_utf8[] = {'p', 'u', 's', 'h', ' ', (char)0xff, (char)0xfe, 'x'};
    size_t before = steps_of(p, 0);
    hostile_case cases[32];
    int n = 0;
    rv_action a;

    memset(long_text, 'a', sizeof long_text);
    memcpy(nan_obs, st->robot_obs, sizeof nan_obs);
    nan_obs[3] = NAN;
    nan_calib.intrinsic[0] = NAN;
    bad_rot.extrinsic[0] = 2.0;
    small_calib.width = small_calib.height = 100;

#define CASE(NAME, WANT, NEEDLE, EDIT)         \
    do {                                      \
        cases[n].name = NAME;                 \
        cases[n].obs = good;                  \
        cases[n].want = WANT;                 \
        cases[n].needle = NEEDLE;             \
        {                                     \
            rv_observation *o = &cases[n].obs; \
            EDIT;                             \
        }                                     \
        ++n;                                  \
    } while (0)

    CASE("NULL static image", RV_INVALID_ARGUMENT, "observation.rgb_static.data", o->rgb_static.data = NULL);
    CASE("NULL gripper image", RV_INVALID_ARGUMENT, "observation.rgb_gripper.data", o->rgb_gripper.data = NULL);
    CASE("zero width", RV_INVALID_ARGUMENT, "observation.rgb_gripper", o->rgb_gripper.width = 0);
    CASE("zero height", RV_INVALID_ARGUMENT, "observation.rgb_static", o->rgb_static.height = 0);
    CASE("overflowing width", RV_INVALID_ARGUMENT, "observation.rgb_static.width", o->rgb_static.width = SIZE_MAX);
    CASE("overflowing height", RV_INVALID_ARGUMENT, "observation.rgb_static", o->rgb_static.height = SIZE_MAX);
    CASE("overflowing stride", RV_INVALID_ARGUMENT, "observation.rgb_gripper", o->rgb_gripper.stride = SIZE_MAX / 2);
    CASE("short stride", RV_INVALID_ARGUMENT, "observation.rgb_static.stride",
         o->rgb_static.stride = o->rgb_static.width * 3 - 1);
    CASE("stride of 1", RV_INVALID_ARGUMENT, "observation.rgb_gripper.stride", o->rgb_gripper.stride = 1);
    CASE("image not its calibration's size", RV_INVALID_ARGUMENT, "static camera", o->rgb_static.width = 100);
    CASE("huge image, small calibration", RV_INVALID_ARGUMENT, "static camera",
         (o->rgb_static.width = 1u << 30, o->rgb_static.height = 1u << 30));
    CASE("NULL static calibration", RV_INVALID_ARGUMENT, "observation.calib_static", o->calib_static = NULL);
    CASE("NULL gripper calibration", RV_INVALID_ARGUMENT, "observation.calib_gripper", o->calib_gripper = NULL);
    CASE("NaN calibration", RV_INVALID_ARGUMENT, "static camera calibration", o->calib_static = &nan_calib);
    CASE("not a rotation", RV_INVALID_ARGUMENT, "gripper camera calibration", o->calib_gripper = &bad_rot);
    CASE("camera not the model's size", RV_INVALID_ARGUMENT, "cameras.static",
         (o->calib_static = &small_calib, o->rgb_static.width = 100, o->rgb_static.height = 100));
    CASE("NULL robot_obs", RV_INVALID_ARGUMENT, "observation.robot_obs", o->robot_obs = NULL);
    CASE("NaN robot_obs", RV_INVALID_ARGUMENT, "robot state", o->robot_obs = nan_obs);
    CASE("NULL instruction with a length", RV_INVALID_ARGUMENT, "observation.instruction", o->instruction = NULL);
    CASE("non-UTF-8 instruction", RV_INVALID_ARGUMENT, "observation.instruction: is not valid UTF-8",
         (o->instruction = not_utf8, o->instruction_len = sizeof not_utf8));
    CASE("instruction over the limit", RV_INVALID_ARGUMENT, "observation.instruction_len",
         (o->instruction = long_text, o->instruction_len = sizeof long_text));
    CASE("overflowing instruction length", RV_INVALID_ARGUMENT, "observation.instruction_len",
         o->instruction_len = SIZE_MAX);
#undef CASE

    for (int i = 0; i < n; ++i) {
        memset(&a, 0x5a, sizeof a);
        expect(cases[i].name, rv_policy_step(p, &cases[i].obs, &a), cases[i].want, cases[i].needle);
        if (!action_is_zero(&a)) fail("%s: the action is not zeroed", cases[i].name);
    }
    expect("NULL observation", rv_policy_step(p, NULL, &a), RV_INVALID_ARGUMENT, "observation");
    expect("NULL action", rv_policy_step(p, &good, NULL), RV_INVALID_ARGUMENT, "action");
    expect("robot not a slot", rv_policy_step_robot(p, 3, &good, &a), RV_INVALID_ARGUMENT, "robot");
    expect("robot SIZE_MAX", rv_policy_step_robot(p, SIZE_MAX, &good, &a), RV_INVALID_ARGUMENT, "robot");
    expect("reset_robot not a slot", rv_policy_reset_robot(p, 99), RV_INVALID_ARGUMENT, "robot");
    {
        size_t steps;
        const char *w = NULL;
        rv_batch_entry e[2];
        rv_action acts[2];
        rv_status sts[2];
        expect("robot_steps(NULL out)", rv_policy_robot_steps(p, 0, NULL), RV_INVALID_ARGUMENT, "steps");
        expect("robot_steps(not a slot)", rv_policy_robot_steps(p, 3, &steps), RV_INVALID_ARGUMENT, "robot");
        expect("warning(NULL out)", rv_policy_warning(p, 0, 0, NULL), RV_INVALID_ARGUMENT, "warning");
        expect("warning(index out of range)", rv_policy_warning(p, 0, 1000, &w), RV_INVALID_ARGUMENT, "index");
        expect("warning(robot not a slot)", rv_policy_warning(p, 7, 0, &w), RV_INVALID_ARGUMENT, "robot");
        expect("get_info(NULL out)", rv_policy_get_info(p, NULL), RV_INVALID_ARGUMENT, "info");
        expect("load_warning(NULL out)", rv_policy_load_warning(p, 0, NULL), RV_INVALID_ARGUMENT, "warning");
        expect("load_warning(index)", rv_policy_load_warning(p, 1000, &w), RV_INVALID_ARGUMENT, "index");
        e[0].robot = 0;
        e[0].observation = good;
        e[1] = e[0];
        expect("step_batch(NULL entries)", rv_policy_step_batch(p, NULL, 1, acts, sts), RV_INVALID_ARGUMENT, "entries");
        expect("step_batch(NULL actions)", rv_policy_step_batch(p, e, 1, NULL, sts), RV_INVALID_ARGUMENT, "actions");
        expect("step_batch(NULL statuses)", rv_policy_step_batch(p, e, 1, acts, NULL), RV_INVALID_ARGUMENT, "statuses");
        expect("step_batch(overflowing count)", rv_policy_step_batch(p, e, SIZE_MAX, acts, sts), RV_INVALID_ARGUMENT,
               "count");
        expect("step_batch(count 0)", rv_policy_step_batch(p, NULL, 0, NULL, NULL), RV_OK, NULL);
        /* Both entries fail: the call names each. */
        e[0].robot = 5;
        e[1].observation.rgb_gripper.data = NULL;
        expect("step_batch(two bad entries)", rv_policy_step_batch(p, e, 2, acts, sts), RV_INVALID_ARGUMENT,
               "entries[1].observation.rgb_gripper.data");
        if (sts[0] != RV_INVALID_ARGUMENT || sts[1] != RV_INVALID_ARGUMENT) fail("step_batch: entry statuses");
        if (!strstr(rv_batch_error_message(0), "entries[0].robot")) fail("batch message 0: %s", rv_batch_error_message(0));
        if (!strstr(rv_batch_error_message(1), "rgb_gripper.data")) fail("batch message 1: %s", rv_batch_error_message(1));
        if (rv_batch_error_message(2)[0] != '\0') fail("batch message out of range is not empty");
        if (!action_is_zero(&acts[0]) || !action_is_zero(&acts[1])) fail("step_batch: failed entries' actions not zeroed");
    }
    if (steps_of(p, 0) != before) fail("hostile calls changed robot 0's history (%zu steps, was %zu)", steps_of(p, 0), before);
    printf("hostile calls: %d bad observations, NULL for every pointer argument, bad ids, indices and counts: each a status and a message naming it\n", n);
}

/* ---- 4. valid but unusual inputs ---------------------------------------------------------- */

static void unusual(rv_policy *p) {
    const ep_step *st = &episode.step[0];
    rv_observation obs = ep_observation(st);
    size_t pad = 7;
    size_t stride0 = st->width[0] * 3 + pad, stride1 = st->width[1] * 3 + 13;
    uint8_t *padded0 = (uint8_t *)malloc(stride0 * st->height[0]);
    uint8_t *padded1 = (uint8_t *)malloc(stride1 * st->height[1]);
    rv_action a;
    const char *w;
    static char long_text[10000];
    for (uint32_t y = 0; y < st->height[0]; ++y) {
        memcpy(padded0 + y * stride0, st->rgb[0] + (size_t)y * st->width[0] * 3, st->width[0] * 3);
        memset(padded0 + y * stride0 + st->width[0] * 3, 0xee, pad);
    }
    for (uint32_t y = 0; y < st->height[1]; ++y) {
        memcpy(padded1 + y * stride1, st->rgb[1] + (size_t)y * st->width[1] * 3, st->width[1] * 3);
        memset(padded1 + y * stride1 + st->width[1] * 3, 0x11, 13);
    }
    obs.rgb_static.data = padded0;
    obs.rgb_static.stride = stride0;
    obs.rgb_gripper.data = padded1;
    obs.rgb_gripper.stride = stride1;
    expect("reset_robot(1)", rv_policy_reset_robot(p, 1), RV_OK, NULL);
    expect("strided images", rv_policy_step_robot(p, 1, &obs, &a), RV_OK, NULL);
    if (memcmp(a.arm, first_action.arm, sizeof a.arm) || a.gripper != first_action.gripper ||
        a.gripper_prob != first_action.gripper_prob)
        fail("strided images gave another action than contiguous ones");
    /* The copy buffers are reused: a second strided step is still right. */
    expect("reset_robot(1)", rv_policy_reset_robot(p, 1), RV_OK, NULL);
    expect("strided images again", rv_policy_step_robot(p, 1, &obs, &a), RV_OK, NULL);
    if (memcmp(a.arm, first_action.arm, sizeof a.arm)) fail("strided images (second time) gave another action");
    free(padded0);
    free(padded1);

    obs = ep_observation(st);
    for (size_t i = 0; i < sizeof long_text; ++i) long_text[i] = "push the block "[i % 15];
    obs.instruction = long_text;
    obs.instruction_len = sizeof long_text;
    expect("long instruction", rv_policy_step_robot(p, 1, &obs, &a), RV_OK, NULL);
    w = NULL;
    if (a.warning_count != 1 || rv_policy_warning(p, 1, 0, &w) != RV_OK || !strstr(w, "truncated"))
        fail("long instruction: expected one warning of truncation, got %zu (%s)", a.warning_count, w ? w : "");
    obs.instruction = NULL;
    obs.instruction_len = 0;
    expect("empty instruction", rv_policy_step_robot(p, 1, &obs, &a), RV_OK, NULL);
    w = NULL;
    if (a.warning_count != 1 || rv_policy_warning(p, 1, 0, &w) != RV_OK || !strstr(w, "empty"))
        fail("empty instruction: expected one warning, got %zu (%s)", a.warning_count, w ? w : "");
    if (steps_of(p, 1) != 3) fail("robot 1: %zu steps, expected 3", steps_of(p, 1));
    expect("reset_robot(1)", rv_policy_reset_robot(p, 1), RV_OK, NULL);
    printf("strided images (copied, same action bit for bit), a 10000-byte and an empty instruction (warnings): ok\n");
}

/* ---- 5. two threads at once ---------------------------------------------------------------- */

typedef struct thread_job {
    rv_policy *policy;
    size_t robot;
    int use_batch;
    int failures;
    double worst;
} thread_job;

static void *thread_main(void *arg) {
    thread_job *job = (thread_job *)arg;
    char who[64];
    snprintf(who, sizeof who, "thread (robot %zu, %s)", job->robot, job->use_batch ? "step_batch" : "step_robot");
    if (rv_policy_reset_robot(job->policy, job->robot) != RV_OK) ++job->failures;
    for (uint32_t s = 0; s < episode.steps; ++s) {
        const ep_step *st = &episode.step[s];
        rv_action a;
        rv_status status;
        if (st->reset && rv_policy_reset_robot(job->policy, job->robot) != RV_OK) ++job->failures;
        if (job->use_batch) {
            rv_batch_entry e;
            rv_status entry;
            e.robot = job->robot;
            e.observation = ep_observation(st);
            status = rv_policy_step_batch(job->policy, &e, 1, &a, &entry);
        } else {
            rv_observation obs = ep_observation(st);
            status = rv_policy_step_robot(job->policy, job->robot, &obs, &a);
        }
        if (status != RV_OK || rv_last_error_message()[0] != '\0') {
            fprintf(stderr, "FAIL %s step %u: %s %s\n", who, s, rv_status_name(status), rv_last_error_message());
            ++job->failures;
            continue;
        }
        job->failures += ep_check(who, s, st, a.arm, a.gripper, a.gripper_prob, &job->worst);
        /* A failing call between steps: this thread's message is its own. */
        if (s % 5 == 2) {
            rv_observation obs = ep_observation(st);
            obs.robot_obs = NULL;
            status = job->use_batch ? rv_policy_step_robot(job->policy, job->robot, &obs, &a)
                                    : rv_policy_step_robot(job->policy, 99, &obs, &a);
            const char *want = job->use_batch ? "observation.robot_obs" : "robot: id 99";
            if (status != RV_INVALID_ARGUMENT || !strstr(rv_last_error_message(), want)) {
                fprintf(stderr, "FAIL %s: the thread's own error (%s) is \"%s\"\n", who, want, rv_last_error_message());
                ++job->failures;
            }
        }
    }
    return NULL;
}

static void two_threads(rv_policy *p) {
    pthread_t t[2];
    thread_job jobs[2] = {{p, 1, 0, 0, 0}, {p, 2, 1, 0, 0}};
    double t0 = now_ms();
    for (int i = 0; i < 2; ++i)
        if (pthread_create(&t[i], NULL, thread_main, &jobs[i])) fail("pthread_create");
    for (int i = 0; i < 2; ++i) pthread_join(t[i], NULL);
    failures += jobs[0].failures + jobs[1].failures;
    printf("two threads stepping robots 1 and 2 at once: %.0f ms, worst rel %.3e and %.3e, %s\n", now_ms() - t0,
           jobs[0].worst, jobs[1].worst, jobs[0].failures + jobs[1].failures ? "FAILED" : "ok");
}

/* ---- 6. batches ---------------------------------------------------------------------------- */

static void batches(rv_policy *p) {
    double worst = 0;
    expect("reset_robot(1)", rv_policy_reset_robot(p, 1), RV_OK, NULL);
    expect("reset_robot(2)", rv_policy_reset_robot(p, 2), RV_OK, NULL);
    for (uint32_t s = 0; s < episode.steps; ++s) {
        const ep_step *st = &episode.step[s];
        rv_batch_entry e[3];
        rv_action a[3];
        rv_status sts[3];
        int n = 2;
        if (st->reset) {
            expect("reset_robot(1)", rv_policy_reset_robot(p, 1), RV_OK, NULL);
            expect("reset_robot(2)", rv_policy_reset_robot(p, 2), RV_OK, NULL);
        }
        e[0].robot = 1;
        e[0].observation = ep_observation(st);
        e[1].robot = 2;
        e[1].observation = e[0].observation;
        if (s == 3) {
            /* A failing entry between the two: the others still step. */
            e[2] = e[1];
            e[1].robot = 0;
            e[1].observation.calib_static = NULL;
            n = 3;
        }
        rv_status status = rv_policy_step_batch(p, e, (size_t)n, a, sts);
        if (n == 3) {
            expect("batch with a failing entry", status, RV_INVALID_ARGUMENT, "entries[1].observation.calib_static");
            if (sts[0] != RV_OK || sts[1] != RV_INVALID_ARGUMENT || sts[2] != RV_OK) fail("batch entry statuses");
            if (!action_is_zero(&a[1])) fail("a failed batch entry's action is not zero");
            a[1] = a[2];
        } else {
            expect("batch", status, RV_OK, NULL);
        }
        failures += ep_check("rv_policy_step_batch robot 1", s, st, a[0].arm, a[0].gripper, a[0].gripper_prob, &worst);
        failures += ep_check("rv_policy_step_batch robot 2", s, st, a[1].arm, a[1].gripper, a[1].gripper_prob, &worst);
    }
    printf("episode through rv_policy_step_batch (robots 1 and 2 in each batch): worst rel %.3e\n", worst);
}

/* ---- --bench N: the overhead measurement alone (docs/embedding.md, "Overhead") ---------- */

static int bench(rv_policy *p, int steps) {
    const ep_step *st = &episode.step[0];
    rv_observation obs = ep_observation(st);
    double *overhead = (double *)malloc(sizeof(double) * (size_t)steps);
    double *latency = (double *)malloc(sizeof(double) * (size_t)steps);
    double *after = (double *)malloc(sizeof(double) * (size_t)steps);
    /* Past the 12-step window first (the steady state), as the Rust side times it. */
    for (int i = 0; i < steps + 20; ++i) {
        rv_action a;
        double t0 = now_ms();
        rv_status s = rv_policy_step(p, &obs, &a);
        double wall = now_ms() - t0;
        if (s != RV_OK) {
            fprintf(stderr, "FAIL bench step: %s\n", rv_last_error_message());
            return 1;
        }
        /* The cheapest call that takes the policy's lock, right after the step: what any call
         * costs while the caches still hold the step's data. */
        t0 = now_ms();
        size_t n;
        rv_policy_robot_steps(p, 0, &n);
        double call = now_ms() - t0;
        if (i >= 20) {
            overhead[i - 20] = (wall - a.latency_ms) * 1e3;
            latency[i - 20] = a.latency_ms;
            after[i - 20] = call * 1e3;
        }
    }
    qsort(overhead, (size_t)steps, sizeof(double), cmp_double);
    qsort(latency, (size_t)steps, sizeof(double), cmp_double);
    qsort(after, (size_t)steps, sizeof(double), cmp_double);
    printf("C rv_policy_step: %d steps, latency_ms median %.2f ms; wall - latency_ms: median %.1f us, p90 %.1f us, "
           "min %.1f us; rv_policy_robot_steps right after a step: median %.2f us\n",
           steps, latency[steps / 2], overhead[steps / 2], overhead[(int)((steps - 1) * 0.9)], overhead[0],
           after[steps / 2]);
    free(overhead);
    free(latency);
    free(after);
    return 0;
}

/* RV_TEST_PIN=lib1:lib2: load these libraries for good (RTLD_NODELETE) before anything else.
 * scripts/test-c.sh names the Vulkan drivers under LeakSanitizer: the Vulkan loader unloads a
 * driver (and the LLVM it links) when an instance is destroyed, which unmaps the driver's
 * globals, so LeakSanitizer no longer sees the pointers they hold and reports the driver's
 * process-wide allocations as leaks, in a module it can no longer name or suppress. */
static void pin_libraries(void) {
    const char *list = getenv("RV_TEST_PIN");
    char path[4096];
    while (list && *list) {
        size_t n = strcspn(list, ":");
        if (n > 0 && n < sizeof path) {
            memcpy(path, list, n);
            path[n] = '\0';
            if (!dlopen(path, RTLD_NOW | RTLD_NODELETE)) fprintf(stderr, "note: cannot pin %s: %s\n", path, dlerror());
        }
        list += n + (list[n] == ':');
    }
}

int main(int argc, char **argv) {
    int quick = argc > 3 && strcmp(argv[3], "--quick") == 0;
    int bench_steps = argc > 4 && strcmp(argv[3], "--bench") == 0 ? atoi(argv[4]) : 0;
    rv_policy *p = NULL;
    rv_load_options o;
    rv_policy_info info;
    char version[32];
    double t0;
    if (argc < 3) {
        fprintf(stderr, "usage: test_c_api WEIGHTS EPISODE.bin [--quick | --bench STEPS]\n");
        return 2;
    }
    pin_libraries();
    weights_path = argv[1];
    if (ep_load(argv[2], &episode)) return 2;
    if (bench_steps > 0) {
        int r;
        o = rv_load_options_default();
        o.weights = weights_path;
        if (rv_policy_load(&o, &p) != RV_OK) {
            fprintf(stderr, "FAIL load: %s\n", rv_last_error_message());
            return 1;
        }
        r = bench(p, bench_steps);
        rv_policy_free(p);
        ep_free(&episode);
        return r;
    }
    snprintf(version, sizeof version, "%d.%d.%d", RV_VERSION_MAJOR, RV_VERSION_MINOR, RV_VERSION_PATCH);
    if (strcmp(rv_version(), version)) fail("rv_version() is %s, the header says %s", rv_version(), version);

    failed_loads(argv[2]);

    o = rv_load_options_default();
    o.weights = weights_path;
    o.max_robots = 3;
    o.max_batch = 2;
    t0 = now_ms();
    expect("load", rv_policy_load(&o, &p), RV_OK, NULL);
    if (!p) {
        fprintf(stderr, "FAIL: cannot load %s: %s\n", weights_path, rv_last_error_message());
        ep_free(&episode);
        return 1;
    }
    expect("get_info", rv_policy_get_info(p, &info), RV_OK, NULL);
    printf("librobouniview %s; loaded in %.0f ms on %s (kernels %s)\n", rv_version(), now_ms() - t0, info.adapter,
           info.kernels);
    if (info.max_robots != 3 || info.max_batch != 2 || info.weights_f16 || info.config_json[0] != '{' ||
        !info.adapter[0] || !info.backend[0] || !info.device_type[0])
        fail("rv_policy_get_info: max_robots %zu, max_batch %zu, config %.20s", info.max_robots, info.max_batch,
             info.config_json);
    for (size_t i = 0; i < info.load_warning_count; ++i) {
        const char *w = NULL;
        expect("load_warning", rv_policy_load_warning(p, i, &w), RV_OK, NULL);
        printf("load warning: %s\n", w);
    }

    replay_robot0(p);
    hostile(p);
    unusual(p);
    if (!quick) {
        two_threads(p);
        batches(p);
    }
    rv_policy_free(p);
    ep_free(&episode);
    if (failures) {
        fprintf(stderr, "%d checks FAILED\n", failures);
        return 1;
    }
    printf("C API: every check passed%s\n", quick ? " (--quick)" : "");
    return 0;
}
