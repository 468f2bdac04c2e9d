// robouniview.hpp: a header-only C++17 wrapper of the robouniview C API (robouniview.h).
//
// RAII handles, exceptions that carry the status and the library's message, and span-style
// views over the caller's memory (nothing is copied that the C API reads in place). Link the
// C library as usual (CMake: the target robouniview::robouniview_cpp, which adds C++17;
// pkg-config: robouniview). docs/embedding.md is the guide.
//
//   robouniview::LoadOptions options;
//   options.weights = "weights/robouniview.safetensors";
//   robouniview::Policy policy(options);
//   robouniview::Camera calib_static = robouniview::Camera::calvin_static();
//   robouniview::Action a = policy.step(robouniview::Observation(
//       robouniview::Image(static_rgb, 200, 200), robouniview::Image(gripper_rgb, 84, 84),
//       calib_static, calib_gripper, robot_obs, "push the pink block to the left"));
//
// Threads: as the C API. A Policy is internally locked; one Policy may be stepped from several
// threads at once (the steps serialize). Step a given robot slot from one thread at a time: its
// warnings are read just after its step.
#ifndef ROBOUNIVIEW_HPP
#define ROBOUNIVIEW_HPP

#include <array>
#include <cstddef>
#include <cstdint>
#include <limits>
#include <stdexcept>
#include <string>
#include <string_view>
#include <type_traits>
#include <utility>
#include <vector>

#include "robouniview.h"

namespace robouniview {

/// The C API's rv_status values.
enum class Status : std::int32_t {
    Ok = RV_OK,
    InvalidArgument = RV_INVALID_ARGUMENT,
    File = RV_FILE,
    Format = RV_FORMAT,
    NoDevice = RV_NO_DEVICE,
    DeviceLost = RV_DEVICE_LOST,
    OutOfMemory = RV_OUT_OF_MEMORY,
    NonFiniteStep = RV_NON_FINITE_STEP,
    Internal = RV_INTERNAL,
};

/// The name of a status (`"RV_INVALID_ARGUMENT"`).
inline const char* status_name(Status s) noexcept { return rv_status_name(static_cast<std::int32_t>(s)); }

/// What every failing call throws: the status and the library's message (which names the
/// argument, camera, tensor or file that is wrong).
class Error : public std::runtime_error {
public:
    Error(Status status, const std::string& message) : std::runtime_error(message), status_(status) {}
    /// The C API's status.
    Status status() const noexcept { return status_; }
    /// The status's name.
    const char* status_name() const noexcept { return robouniview::status_name(status_); }

private:
    Status status_;
};

namespace detail {
/// Throw the calling thread's last error when `s` is not RV_OK.
inline void check(rv_status s) {
    if (s != RV_OK) {
        throw Error(static_cast<Status>(s), rv_last_error_message());
    }
}

template <class C, class T, class = void>
struct is_container : std::false_type {};
template <class C, class T>
struct is_container<C, T,
                    std::void_t<decltype(std::declval<C&>().data()), decltype(std::declval<C&>().size())>>
    : std::is_convertible<decltype(std::declval<C&>().data()), T*> {};
}  // namespace detail

/// A std::span-style view of `size()` elements in the caller's memory (C++17 has no std::span):
/// from a pointer and a size, a C array, or any contiguous container (std::vector,
/// std::array, std::string, Eigen's Map, a ROS message's array).
template <class T>
class Span {
public:
    using element_type = T;
    using value_type = std::remove_cv_t<T>;

    constexpr Span() noexcept = default;
    constexpr Span(T* data, std::size_t size) noexcept : data_(data), size_(size) {}
    template <std::size_t N>
    constexpr Span(T (&array)[N]) noexcept : data_(array), size_(N) {}
    template <class C, class = std::enable_if_t<detail::is_container<C, T>::value>>
    constexpr Span(C& container) noexcept(noexcept(container.data())) : data_(container.data()), size_(container.size()) {}

    constexpr T* data() const noexcept { return data_; }
    constexpr std::size_t size() const noexcept { return size_; }
    constexpr bool empty() const noexcept { return size_ == 0; }
    constexpr T& operator[](std::size_t i) const noexcept { return data_[i]; }
    constexpr T* begin() const noexcept { return data_; }
    constexpr T* end() const noexcept { return data_ + size_; }

private:
    T* data_ = nullptr;
    std::size_t size_ = 0;
};

/// An RGB8 image in the caller's memory (read during a step only): `height` rows of `width`
/// pixels of 3 bytes, row `y` at `bytes.data() + y * stride` (stride 0: `width * 3`). The
/// constructor checks that `bytes` holds the whole image, so a step never reads past it.
class Image {
public:
    Image(Span<const std::uint8_t> bytes, std::size_t width, std::size_t height, std::size_t stride = 0)
        : image_{bytes.data(), width, height, stride} {
        constexpr std::size_t max = std::numeric_limits<std::size_t>::max();
        std::size_t row = width <= max / 3 ? width * 3 : 0;
        std::size_t step = stride == 0 ? row : stride;
        if (width == 0 || height == 0 || row == 0) {
            return;  // the library names the bad size at the step
        }
        if (step < row) {
            return;  // the library names the short stride at the step
        }
        bool overflow = height - 1 > (max - row) / step;
        if (overflow || bytes.size() < (height - 1) * step + row) {
            throw Error(Status::InvalidArgument,
                        "image: " + std::to_string(bytes.size()) + " bytes given, a " + std::to_string(width) + "x" +
                            std::to_string(height) + " RGB8 image with a row stride of " + std::to_string(step) +
                            " bytes needs " + (overflow ? std::string("more than the address space")
                                                        : std::to_string((height - 1) * step + row)));
        }
    }

    std::size_t width() const noexcept { return image_.width; }
    std::size_t height() const noexcept { return image_.height; }
    std::size_t stride() const noexcept { return image_.stride; }
    /// The C view.
    const rv_image& c() const noexcept { return image_; }

private:
    rv_image image_;
};

/// A camera calibration (extrinsic world -> camera in OpenCV axes, intrinsic K, the image size
/// it is for), held by value.
class Camera {
public:
    /// From row-major matrices: `extrinsic[4 * row + col]`, `intrinsic[3 * row + col]`.
    Camera(const std::array<double, 16>& extrinsic, const std::array<double, 9>& intrinsic, std::size_t width,
           std::size_t height) noexcept {
        for (std::size_t i = 0; i < 16; ++i) camera_.extrinsic[i] = extrinsic[i];
        for (std::size_t i = 0; i < 9; ++i) camera_.intrinsic[i] = intrinsic[i];
        camera_.width = width;
        camera_.height = height;
    }
    /// From the C struct.
    explicit Camera(const rv_camera& camera) noexcept : camera_(camera) {}

    /// A CALVIN / PyBullet camera: its 16-value view matrix (column-major, as PyBullet returns
    /// it), vertical field of view in degrees and image size (`rv_camera_from_calvin`).
    static Camera from_calvin(const std::array<double, 16>& view_matrix, double fov_deg, std::size_t width,
                              std::size_t height) {
        rv_camera c{};
        detail::check(rv_camera_from_calvin(view_matrix.data(), fov_deg, width, height, &c));
        return Camera(c);
    }
    /// A camera at `eye` looking at `target` with `up` (`rv_camera_look_at`).
    static Camera look_at(const std::array<double, 3>& eye, const std::array<double, 3>& target,
                          const std::array<double, 3>& up, double fov_deg, std::size_t width, std::size_t height) {
        rv_camera c{};
        detail::check(rv_camera_look_at(eye.data(), target.data(), up.data(), fov_deg, width, height, &c));
        return Camera(c);
    }
    /// CALVIN's static camera (fov 10, 200 x 200).
    static Camera calvin_static() {
        rv_camera c{};
        detail::check(rv_camera_calvin_static(&c));
        return Camera(c);
    }

    Span<const double> extrinsic() const noexcept { return Span<const double>(camera_.extrinsic, 16); }
    Span<const double> intrinsic() const noexcept { return Span<const double>(camera_.intrinsic, 9); }
    std::size_t width() const noexcept { return camera_.width; }
    std::size_t height() const noexcept { return camera_.height; }
    /// The C struct.
    const rv_camera& c() const noexcept { return camera_; }

private:
    rv_camera camera_{};
};

/// One control step's input: views of the images, robot state and instruction (the caller's
/// memory, which must outlive the step), and both calibrations by value.
class Observation {
public:
    /// `robot_obs`: 15 floats (CALVIN `robot_obs`); `instruction`: UTF-8.
    Observation(Image rgb_static, Image rgb_gripper, Camera calib_static, Camera calib_gripper,
                Span<const float> robot_obs, std::string_view instruction)
        : rgb_static_(rgb_static),
          rgb_gripper_(rgb_gripper),
          calib_static_(calib_static),
          calib_gripper_(calib_gripper),
          robot_obs_(robot_obs),
          instruction_(instruction) {
        if (robot_obs.size() != RV_ROBOT_OBS_LEN) {
            throw Error(Status::InvalidArgument, "robot_obs: has " + std::to_string(robot_obs.size()) +
                                                     " values, expected " + std::to_string(RV_ROBOT_OBS_LEN));
        }
    }

    const Image& rgb_static() const noexcept { return rgb_static_; }
    const Image& rgb_gripper() const noexcept { return rgb_gripper_; }
    const Camera& calib_static() const noexcept { return calib_static_; }
    const Camera& calib_gripper() const noexcept { return calib_gripper_; }
    Span<const float> robot_obs() const noexcept { return robot_obs_; }
    std::string_view instruction() const noexcept { return instruction_; }

    /// The C view (valid while this Observation lives).
    rv_observation c() const noexcept {
        rv_observation o{};
        o.rgb_static = rgb_static_.c();
        o.rgb_gripper = rgb_gripper_.c();
        o.calib_static = &calib_static_.c();
        o.calib_gripper = &calib_gripper_.c();
        o.robot_obs = robot_obs_.data();
        o.instruction = instruction_.data();
        o.instruction_len = instruction_.size();
        return o;
    }

private:
    Image rgb_static_;
    Image rgb_gripper_;
    Camera calib_static_;
    Camera calib_gripper_;
    Span<const float> robot_obs_;
    std::string_view instruction_;
};

/// A step's action.
struct Action {
    /// Relative end-effector action in [-1, 1]: position (3), orientation (3).
    std::array<float, 6> arm{};
    /// +1 open, -1 close.
    float gripper = 0.0f;
    /// The gripper head's sigmoid output.
    float gripper_prob = 0.0f;
    /// Milliseconds of the step inside the runtime.
    double latency_ms = 0.0;
    /// A truncated or empty instruction, a camera that sees none of the workspace grid.
    std::vector<std::string> warnings;

    /// The 7 values: arm, then gripper.
    std::array<float, 7> as_array() const noexcept {
        return {arm[0], arm[1], arm[2], arm[3], arm[4], arm[5], gripper};
    }
};

/// A GPU backend.
enum class Backend : rv_backend {
    Auto = RV_BACKEND_AUTO,
    Vulkan = RV_BACKEND_VULKAN,
    Gl = RV_BACKEND_GL,
    Metal = RV_BACKEND_METAL,
    Dx12 = RV_BACKEND_DX12,
};

/// How to load a policy (rv_load_options; the defaults are rv_load_options_default()'s).
struct LoadOptions {
    /// Path of the weight file. Required.
    std::string weights;
    /// Path of a tokenizer.json; empty: the one the weight file embeds.
    std::string tokenizer;
    /// The backend (default: any).
    Backend backend = static_cast<Backend>(rv_load_options_default().backend);
    /// A case-insensitive substring of the adapter's name; empty: the best adapter.
    std::string adapter;
    /// Store the matmul weights as f16 on the GPU.
    bool weights_f16 = rv_load_options_default().weights_f16;
    /// Robot slots (ids 0..max_robots), each with its own history.
    std::size_t max_robots = rv_load_options_default().max_robots;
    /// Robots one batch submission runs together.
    std::size_t max_batch = rv_load_options_default().max_batch;

    /// The C struct (its strings point into this LoadOptions).
    rv_load_options c() const noexcept {
        rv_load_options o = rv_load_options_default();
        o.weights = weights.c_str();
        o.tokenizer = tokenizer.empty() ? nullptr : tokenizer.c_str();
        o.backend = static_cast<rv_backend>(backend);
        o.adapter = adapter.empty() ? nullptr : adapter.c_str();
        o.weights_f16 = weights_f16;
        o.max_robots = max_robots;
        o.max_batch = max_batch;
        return o;
    }
};

/// What a policy tells about itself (rv_policy_info, with its strings copied).
struct PolicyInfo {
    std::string adapter, adapter_name, backend, device_type, driver, kernels, config_json;
    std::size_t max_robots = 0, max_batch = 0;
    bool weights_f16 = false;
    double load_ms = 0.0;
    std::vector<std::string> load_warnings;
};

/// One entry of Policy::step_batch.
struct BatchEntry {
    std::size_t robot;
    Observation observation;
};

/// One result of Policy::step_batch: the action, or the entry's status and message.
struct BatchResult {
    Status status = Status::Ok;
    std::string error;
    Action action;
    bool ok() const noexcept { return status == Status::Ok; }
};

/// A loaded policy (RAII over rv_policy; movable, not copyable).
class Policy {
public:
    /// Load (seconds: the kernels compile here). Throws Error (File, Format, NoDevice, ...).
    explicit Policy(const LoadOptions& options) {
        rv_load_options o = options.c();
        detail::check(rv_policy_load(&o, &policy_));
    }
    /// Take ownership of a handle from rv_policy_load.
    explicit Policy(rv_policy* handle) noexcept : policy_(handle) {}
    Policy(const Policy&) = delete;
    Policy& operator=(const Policy&) = delete;
    Policy(Policy&& other) noexcept : policy_(std::exchange(other.policy_, nullptr)) {}
    Policy& operator=(Policy&& other) noexcept {
        if (this != &other) {
            rv_policy_free(policy_);
            policy_ = std::exchange(other.policy_, nullptr);
        }
        return *this;
    }
    ~Policy() { rv_policy_free(policy_); }

    /// Robot 0's step.
    Action step(const Observation& observation) { return step_robot(0, observation); }

    /// Robot `robot`'s step (0..max_robots). Throws Error; a failed step leaves the history as
    /// it was.
    Action step_robot(std::size_t robot, const Observation& observation) {
        rv_observation o = observation.c();
        rv_action a{};
        detail::check(rv_policy_step_robot(policy_, robot, &o, &a));
        return convert(robot, a);
    }

    /// Several robots' steps: one result per entry (a failed entry is its own result, not an
    /// exception). Throws only for a failure of the call itself.
    std::vector<BatchResult> step_batch(Span<const BatchEntry> entries) {
        std::vector<rv_batch_entry> c(entries.size());
        for (std::size_t i = 0; i < entries.size(); ++i) {
            c[i].robot = entries[i].robot;
            c[i].observation = entries[i].observation.c();
        }
        std::vector<rv_action> actions(entries.size());
        // A failure of the call itself (not of an entry) writes no status: the sentinel stays.
        const rv_status unset = static_cast<rv_status>(-1);
        std::vector<rv_status> statuses(entries.size(), unset);
        rv_status s = rv_policy_step_batch(policy_, c.data(), c.size(), actions.data(), statuses.data());
        if (s != RV_OK && (entries.empty() || statuses[0] == unset)) {
            detail::check(s);
        }
        std::vector<BatchResult> out(entries.size());
        for (std::size_t i = 0; i < entries.size(); ++i) {
            out[i].status = static_cast<Status>(statuses[i]);
            if (statuses[i] == RV_OK) {
                out[i].action = convert(entries[i].robot, actions[i]);
            } else {
                out[i].error = rv_batch_error_message(i);
            }
        }
        return out;
    }

    /// Start robot 0's next subtask (clears its history).
    void reset() { detail::check(rv_policy_reset(policy_)); }
    /// Start robot `robot`'s next subtask.
    void reset_robot(std::size_t robot) { detail::check(rv_policy_reset_robot(policy_, robot)); }
    /// Robot `robot`'s steps since its last reset.
    std::size_t robot_steps(std::size_t robot) const {
        std::size_t n = 0;
        detail::check(rv_policy_robot_steps(policy_, robot, &n));
        return n;
    }

    /// Adapter, kernels, configuration, robot slots, load time and load warnings.
    PolicyInfo info() const {
        rv_policy_info i{};
        detail::check(rv_policy_get_info(policy_, &i));
        PolicyInfo out;
        out.adapter = i.adapter;
        out.adapter_name = i.adapter_name;
        out.backend = i.backend;
        out.device_type = i.device_type;
        out.driver = i.driver;
        out.kernels = i.kernels;
        out.config_json = i.config_json;
        out.max_robots = i.max_robots;
        out.max_batch = i.max_batch;
        out.weights_f16 = i.weights_f16;
        out.load_ms = i.load_ms;
        for (std::size_t k = 0; k < i.load_warning_count; ++k) {
            const char* w = nullptr;
            detail::check(rv_policy_load_warning(policy_, k, &w));
            out.load_warnings.emplace_back(w);
        }
        return out;
    }

    /// The C handle (still owned by this Policy).
    rv_policy* get() const noexcept { return policy_; }
    /// Give up ownership of the C handle (free it with rv_policy_free).
    rv_policy* release() noexcept { return std::exchange(policy_, nullptr); }

private:
    Action convert(std::size_t robot, const rv_action& a) const {
        Action out;
        for (std::size_t i = 0; i < 6; ++i) out.arm[i] = a.arm[i];
        out.gripper = a.gripper;
        out.gripper_prob = a.gripper_prob;
        out.latency_ms = a.latency_ms;
        for (std::size_t k = 0; k < a.warning_count; ++k) {
            const char* w = nullptr;
            if (rv_policy_warning(policy_, robot, k, &w) == RV_OK) out.warnings.emplace_back(w);
        }
        return out;
    }

    rv_policy* policy_ = nullptr;
};

/// The library's version ("0.1.0").
inline std::string_view version() noexcept { return rv_version(); }

}  // namespace robouniview

#endif  // ROBOUNIVIEW_HPP
