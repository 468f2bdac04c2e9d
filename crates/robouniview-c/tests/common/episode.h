/* The recorded tiny episode as the flat file tests/tools/dump_episode.rs writes (its format is in
 * that file), and the comparison `robouniview verify` makes: the arm's 6 values and the gripper
 * probability within relative error 1e-4 (max |got - want| / max |want|), the gripper decision
 * exact. Header-only; used by the C and the C++ test programs. */
#ifndef RV_TEST_EPISODE_H
#define RV_TEST_EPISODE_H

#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>

#include "robouniview.h"

#define EP_REL_TOL 1e-4

typedef struct ep_step {
    uint32_t reset;
    uint32_t width[2], height[2];
    uint8_t *rgb[2];
    rv_camera calib[2];
    float robot_obs[15];
    char *instruction;
    uint32_t instruction_len;
    float action[7];
    float gripper_prob;
} ep_step;

typedef struct ep_episode {
    uint32_t steps;
    ep_step *step;
} ep_episode;

static inline int ep_read(FILE *f, void *dst, size_t n) { return fread(dst, 1, n, f) == n ? 0 : -1; }

static inline void ep_free(ep_episode *e) {
    for (uint32_t s = 0; e->step && s < e->steps; ++s) {
        free(e->step[s].rgb[0]);
        free(e->step[s].rgb[1]);
        free(e->step[s].instruction);
    }
    free(e->step);
    e->step = NULL;
    e->steps = 0;
}

/* 0 on success; -1 with a message on standard error. */
static inline int ep_load(const char *path, ep_episode *e) {
    char magic[8];
    FILE *f = fopen(path, "rb");
    memset(e, 0, sizeof *e);
    if (!f) {
        fprintf(stderr, "%s: cannot open\n", path);
        return -1;
    }
    if (ep_read(f, magic, 8) || memcmp(magic, "RVEPISO1", 8) || ep_read(f, &e->steps, 4) || e->steps > 100000) {
        fprintf(stderr, "%s: not an episode dump\n", path);
        fclose(f);
        return -1;
    }
    e->step = (ep_step *)calloc(e->steps, sizeof(ep_step));
    for (uint32_t s = 0; e->step && s < e->steps; ++s) {
        ep_step *st = &e->step[s];
        int bad = ep_read(f, &st->reset, 4);
        for (int c = 0; c < 2 && !bad; ++c) {
            bad = ep_read(f, &st->width[c], 4) || ep_read(f, &st->height[c], 4) || st->width[c] > 4096 ||
                  st->height[c] > 4096;
            if (!bad) {
                size_t n = (size_t)st->width[c] * st->height[c] * 3;
                st->rgb[c] = (uint8_t *)malloc(n ? n : 1);
                bad = !st->rgb[c] || ep_read(f, st->rgb[c], n);
            }
        }
        for (int c = 0; c < 2 && !bad; ++c) {
            bad = ep_read(f, st->calib[c].extrinsic, sizeof st->calib[c].extrinsic) ||
                  ep_read(f, st->calib[c].intrinsic, sizeof st->calib[c].intrinsic);
            st->calib[c].width = st->width[c];
            st->calib[c].height = st->height[c];
        }
        bad = bad || ep_read(f, st->robot_obs, sizeof st->robot_obs) || ep_read(f, &st->instruction_len, 4) ||
              st->instruction_len > 1000000;
        if (!bad) {
            st->instruction = (char *)malloc(st->instruction_len + 1);
            bad = !st->instruction || ep_read(f, st->instruction, st->instruction_len);
        }
        bad = bad || ep_read(f, st->action, sizeof st->action) || ep_read(f, &st->gripper_prob, 4);
        if (bad) {
            fprintf(stderr, "%s: step %u is truncated or malformed\n", path, s);
            fclose(f);
            ep_free(e);
            return -1;
        }
    }
    fclose(f);
    return e->step ? 0 : -1;
}

/* The step as an observation (pointing into the episode's buffers). */
static inline rv_observation ep_observation(const ep_step *st) {
    rv_observation o;
    memset(&o, 0, sizeof o);
    o.rgb_static.data = st->rgb[0];
    o.rgb_static.width = st->width[0];
    o.rgb_static.height = st->height[0];
    o.rgb_gripper.data = st->rgb[1];
    o.rgb_gripper.width = st->width[1];
    o.rgb_gripper.height = st->height[1];
    o.calib_static = &st->calib[0];
    o.calib_gripper = &st->calib[1];
    o.robot_obs = st->robot_obs;
    o.instruction = st->instruction;
    o.instruction_len = st->instruction_len;
    return o;
}

/* Relative error of the arm (6 values) against the step's expected action. */
static inline double ep_arm_rel(const ep_step *st, const float arm[6]) {
    double max_abs = 0, max_ref = 0;
    for (int i = 0; i < 6; ++i) {
        double d = fabs((double)arm[i] - (double)st->action[i]);
        if (!(d == d) || isinf(d)) return INFINITY;
        if (d > max_abs) max_abs = d;
        if (fabs((double)st->action[i]) > max_ref) max_ref = fabs((double)st->action[i]);
    }
    return max_abs / (max_ref > 1e-30 ? max_ref : 1e-30);
}

/* 0 when the action matches step `s` within verify's tolerance; prints why otherwise.
 * `worst` (may be NULL) keeps the largest relative error seen. */
static inline int ep_check(const char *who, uint32_t s, const ep_step *st, const float arm[6], float gripper,
                    float gripper_prob, double *worst) {
    double rel = ep_arm_rel(st, arm);
    double prob_rel = fabs((double)gripper_prob - st->gripper_prob) / fabs((double)st->gripper_prob);
    if (worst) {
        if (rel > *worst) *worst = rel;
        if (prob_rel > *worst) *worst = prob_rel;
    }
    if (!(rel <= EP_REL_TOL) || !(prob_rel <= EP_REL_TOL) || gripper != st->action[6]) {
        fprintf(stderr,
                "FAIL %s step %u: arm rel %.3e, gripper_prob %.6f (expected %.6f, rel %.3e), gripper %+.0f "
                "(expected %+.0f)\n",
                who, s, rel, gripper_prob, st->gripper_prob, prob_rel, gripper, st->action[6]);
        return 1;
    }
    return 0;
}

#endif /* RV_TEST_EPISODE_H */
