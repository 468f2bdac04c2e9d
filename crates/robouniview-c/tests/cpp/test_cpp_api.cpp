// The C++17 wrapper end to end, built by CMake against the installed package
// (scripts/test-c.sh):
//
//   test_cpp_api WEIGHTS EPISODE.bin
//
// The committed tiny episode replayed through robouniview::Policy::step (robot 0) and, at the
// same time, through Policy::step_batch (robot 1, with a failing entry beside it every step),
// both against the fixture's actions (rel 1e-4, gripper exact); then the exceptions: status and
// message of a bad input, a short image buffer caught by Image, a wrong robot_obs length, a
// missing weight file, and a moved-from Policy.
#include <cmath>
#include <cstdio>
#include <cstring>
#include <iostream>
#include <string>
#include <vector>

#include "episode.h"
#include "robouniview.hpp"

namespace rv = robouniview;

static int failures = 0;

#define CHECK(cond, what)                                  \
    do {                                                   \
        if (!(cond)) {                                     \
            std::cerr << "FAIL " << what << std::endl;     \
            ++failures;                                    \
        }                                                  \
    } while (0)

static rv::Observation observation(const ep_step& st) {
    return rv::Observation(rv::Image(rv::Span<const std::uint8_t>(st.rgb[0], std::size_t(st.width[0]) * st.height[0] * 3),
                                     st.width[0], st.height[0]),
                           rv::Image(rv::Span<const std::uint8_t>(st.rgb[1], std::size_t(st.width[1]) * st.height[1] * 3),
                                     st.width[1], st.height[1]),
                           rv::Camera(st.calib[0]), rv::Camera(st.calib[1]), st.robot_obs,
                           std::string_view(st.instruction, st.instruction_len));
}

// `f` throws rv::Error with `status` and a message containing `needle`.
template <class F>
static void expect_error(const char* what, F f, rv::Status status, const char* needle) {
    try {
        f();
        CHECK(false, what << ": no exception");
    } catch (const rv::Error& e) {
        CHECK(e.status() == status, what << ": status " << e.status_name() << " (" << e.what() << ")");
        CHECK(std::strstr(e.what(), needle) != nullptr, what << ": message \"" << e.what() << "\" does not name " << needle);
    }
}

int main(int argc, char** argv) {
    if (argc < 3) {
        std::cerr << "usage: test_cpp_api WEIGHTS EPISODE.bin" << std::endl;
        return 2;
    }
    ep_episode episode;
    if (ep_load(argv[2], &episode)) return 2;
    try {
        rv::LoadOptions options;
        options.weights = argv[1];
        options.max_robots = 2;
        rv::Policy policy(options);
        rv::PolicyInfo info = policy.info();
        std::cout << "librobouniview " << rv::version() << " through robouniview.hpp on " << info.adapter << std::endl;
        CHECK(info.max_robots == 2 && info.max_batch == 1 && !info.config_json.empty(), "Policy::info");

        double worst = 0;
        for (std::uint32_t s = 0; s < episode.steps; ++s) {
            const ep_step& st = episode.step[s];
            if (st.reset) {
                policy.reset();
                policy.reset_robot(1);
            }
            rv::Observation obs = observation(st);
            rv::Action a = policy.step(obs);
            failures += ep_check("Policy::step", s, &st, a.arm.data(), a.gripper, a.gripper_prob, &worst);
            if (s == 8) CHECK(a.warnings.size() == 1 && a.warnings[0].find("truncated") != std::string::npos, "step 8's warning");
            std::vector<rv::BatchEntry> batch{{1, obs}, {5, obs}};
            std::vector<rv::BatchResult> results = policy.step_batch(batch);
            CHECK(results.size() == 2 && results[0].ok() && !results[1].ok(), "step_batch results");
            if (results.size() == 2 && results[0].ok()) {
                const rv::Action& b = results[0].action;
                failures += ep_check("Policy::step_batch", s, &st, b.arm.data(), b.gripper, b.gripper_prob, &worst);
                CHECK(results[1].status == rv::Status::InvalidArgument &&
                          results[1].error.find("entries[1].robot") != std::string::npos,
                      "the failing batch entry: " << results[1].error);
            }
        }
        CHECK(policy.robot_steps(0) == 5 && policy.robot_steps(1) == 5, "robot_steps");
        std::cout << "episode through Policy::step and Policy::step_batch: " << episode.steps << " steps, worst rel " << worst
                  << ", gripper decisions exact" << std::endl;

        const ep_step& st = episode.step[0];
        std::vector<float> nan_obs(st.robot_obs, st.robot_obs + 15);
        nan_obs[2] = std::nanf("");
        rv::Observation bad(observation(st).rgb_static(), observation(st).rgb_gripper(), rv::Camera(st.calib[0]),
                            rv::Camera(st.calib[1]), nan_obs, "push");
        expect_error("NaN robot state", [&] { policy.step(bad); }, rv::Status::InvalidArgument, "robot state");
        expect_error("robot not a slot", [&] { policy.step_robot(2, observation(st)); }, rv::Status::InvalidArgument, "robot");
        expect_error("short image buffer",
                     [&] { (void)rv::Image(rv::Span<const std::uint8_t>(st.rgb[0], 100), st.width[0], st.height[0]); },
                     rv::Status::InvalidArgument, "image: 100 bytes given");
        expect_error("robot_obs length",
                     [&] {
                         std::vector<float> short_obs(7, 0.0f);
                         rv::Observation o(observation(st).rgb_static(), observation(st).rgb_gripper(),
                                           rv::Camera(st.calib[0]), rv::Camera(st.calib[1]), short_obs, "x");
                     },
                     rv::Status::InvalidArgument, "robot_obs: has 7 values");
        expect_error("missing weights",
                     [] {
                         rv::LoadOptions o;
                         o.weights = "/nonexistent/w.safetensors";
                         rv::Policy p(o);
                     },
                     rv::Status::File, "/nonexistent/w.safetensors");
        CHECK(policy.robot_steps(0) == 5, "failed steps changed the history");
        rv::Policy moved = std::move(policy);
        expect_error("moved-from Policy", [&] { policy.step(observation(st)); }, rv::Status::InvalidArgument, "policy");
        CHECK(moved.robot_steps(0) == 5, "the moved-to Policy keeps the history");
        rv::Camera calvin = rv::Camera::calvin_static();
        CHECK(calvin.width() == 200 && calvin.extrinsic()[15] == 1.0, "Camera::calvin_static");
    } catch (const rv::Error& e) {
        std::cerr << "FAIL unexpected " << e.status_name() << ": " << e.what() << std::endl;
        ++failures;
    }
    ep_free(&episode);
    if (failures) {
        std::cerr << failures << " checks FAILED" << std::endl;
        return 1;
    }
    std::cout << "C++ API: every check passed" << std::endl;
    return 0;
}
