// rinions_viewer.hpp - optional header-only C++17 wrapper over rinions_viewer.h.
//
// One rinions::Motion per keyframe motion (a member, constructed with the motion's asset
// UUID); update() once per frame; then per joint rotation() / position() say "use this"
// (true) or "keep the keyframe value" (false).  All motions share one process-wide
// source, opened on first use (the only allocation); nothing allocates per frame.
#ifndef RINIONS_VIEWER_HPP
#define RINIONS_VIEWER_HPP

#include <chrono>

#include "rinions_viewer.h"

namespace rinions {

// The process's shared mappings: opened once, closed at exit.
class Source {
public:
    static Source &shared() {
        static Source instance;
        return instance;
    }
    rv_source *get() const { return source_; }
    void setStaleSeconds(double seconds) { rv_source_set_stale_seconds(source_, seconds); }
    Source(const Source &) = delete;
    Source &operator=(const Source &) = delete;

private:
    Source() { rv_source_open(&source_, nullptr); } // $RINIONS_SHM_PREFIX or the viewer names
    ~Source() { rv_source_close(source_); }
    rv_source *source_ = nullptr;
};

// Seconds on a monotonic clock, for callers without a frame timer of their own.
inline double monotonicSeconds() {
    using namespace std::chrono;
    return duration<double>(steady_clock::now().time_since_epoch()).count();
}

class Motion {
public:
    // uuid: the animation's asset UUID, 36 characters (LLUUID::asString() gives that form).
    explicit Motion(const char *uuid) { rv_motion_init(&state_, uuid); }

    // The joint's slot (look it up once, when the animation's joints are known).
    static int jointSlot(const char *jointName) { return rv_joint_slot(jointName); }

    // Once per frame, before the joints: index lookup, writer check, one consistent copy.
    int update(double nowSeconds) { return rv_update(Source::shared().get(), &state_, nowSeconds); }
    int update() { return update(monotonicSeconds()); }

    // true: use out (x, y, z, w); false: keep the keyframe value.
    template <class Real> bool rotation(int slot, Real out[4]) const {
        double q[4];
        if (!rv_rotation(&state_, slot, q)) return false;
        for (int i = 0; i < 4; ++i) out[i] = static_cast<Real>(q[i]);
        return true;
    }
    // true: use out (x, y, z) as the joint position; false: keep the keyframe value.
    template <class Real> bool position(int slot, Real out[3]) const {
        double p[3];
        if (!rv_position(&state_, slot, p)) return false;
        for (int i = 0; i < 3; ++i) out[i] = static_cast<Real>(p[i]);
        return true;
    }
    // Always false: scale keeps the keyframe value.
    template <class Real> bool scale(int slot, Real out[3]) const {
        double v[3];
        if (!rv_scale(&state_, slot, v)) return false;
        for (int i = 0; i < 3; ++i) out[i] = static_cast<Real>(v[i]);
        return true;
    }

    bool live() const { return state_.state == RV_STATE_LIVE || state_.state == RV_STATE_BUSY; }
    int state() const { return state_.state; }
    int channel() const { return state_.channel; }
    const rv_motion &raw() const { return state_; }

private:
    rv_motion state_;
};

} // namespace rinions

#endif // RINIONS_VIEWER_HPP
