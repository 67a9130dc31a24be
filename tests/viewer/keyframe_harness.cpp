// keyframe_harness.cpp - a model of the viewer's keyframe update loop (LLKeyframeMotion)
// patched exactly as docs/viewer.md says, driven line by line from stdin by
// tests/test_viewer_kit.py.  It is not viewer code: just the same shape (a motion with an
// asset UUID, joint motions with rotation / position / scale curves gated on the joint
// state's usage, a loop that applies the keyframes), so the guide's steps can be run.
//
//   keyframe_harness UUID [STALE_SECONDS]      (the prefix comes from RINIONS_SHM_PREFIX)
//   commands: joints | frame | loop SECONDS | bench FRAMES | quit
#include <algorithm>
#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <string>
#include <vector>

#include "rinions_viewer.hpp"

namespace {

struct Quat { float x = 0, y = 0, z = 0, w = 1; };
struct Vec3 { float x = 0, y = 0, z = 0; };

enum Usage : unsigned { POS = 1, ROT = 2, SCALE = 4 }; // like LLJointState's usage bits

Quat nlerp(float u, const Quat &a, const Quat &b) {
    Quat q{a.x + (b.x - a.x) * u, a.y + (b.y - a.y) * u, a.z + (b.z - a.z) * u, a.w + (b.w - a.w) * u};
    float n = std::sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w);
    q.x /= n; q.y /= n; q.z /= n; q.w /= n;
    return q;
}
Vec3 lerp(float u, const Vec3 &a, const Vec3 &b) {
    return Vec3{a.x + (b.x - a.x) * u, a.y + (b.y - a.y) * u, a.z + (b.z - a.z) * u};
}

// Two keys, at 0 and at the duration (the dummy target animation has changing keys).
template <class V, V (*Interp)(float, const V &, const V &)> struct Curve {
    int numKeys = 0;
    V first, last;
    V getValue(float time, float duration) const { return Interp(time / duration, first, last); }
};
using RotationCurve = Curve<Quat, nlerp>;
using PositionCurve = Curve<Vec3, lerp>;
using ScaleCurve = Curve<Vec3, lerp>;

struct JointState { // what the pose blender gets
    unsigned usage = 0;
    Quat rotation; Vec3 position; Vec3 scale;
    Quat keyRotation; Vec3 keyPosition; Vec3 keyScale; // the curves' values, for the test
    bool rotFromShm = false, posFromShm = false, scaleFromShm = false;
};

class KeyframeMotion;

struct JointMotion {
    std::string jointName;
    unsigned usage = 0;
    int rinionsSlot = RV_NO_JOINT; // guide step 3: looked up once, when the joints are known
    RotationCurve rotationCurve;
    PositionCurve positionCurve;
    ScaleCurve scaleCurve;
    // guide step 4: the owning motion as an extra, defaulted argument
    void update(JointState &state, float time, float duration, const KeyframeMotion *owner = nullptr);
};

class KeyframeMotion {
public:
    // guide step 2: the constructor hands the asset UUID to the reader
    explicit KeyframeMotion(const std::string &assetId) : mID(assetId), mRinions(assetId.c_str()) {}

    void addJoint(const char *name, unsigned usage, int index) {
        JointMotion jm;
        jm.jointName = name;
        jm.usage = usage;
        jm.rinionsSlot = rinions::Motion::jointSlot(name);
        float a = 0.1f * static_cast<float>(index + 1); // a distinct swing per joint
        jm.rotationCurve.numKeys = 2;
        jm.rotationCurve.last = Quat{0.f, 0.f, std::sin(a / 2), std::cos(a / 2)};
        if (usage & POS) {
            jm.positionCurve.numKeys = 2;
            jm.positionCurve.last = Vec3{0.f, 0.f, 0.1f};
        }
        if (usage & SCALE) {
            jm.scaleCurve.numKeys = 2;
            jm.scaleCurve.first = Vec3{1.f, 1.f, 1.f};
            jm.scaleCurve.last = Vec3{1.1f, 1.1f, 1.1f};
        }
        mJoints.push_back(jm);
        JointState st;
        st.usage = usage;
        mStates.push_back(st);
    }

    // guide step 5: once per frame, the reader's update, then the joints with the owner
    void applyKeyframes(float time) {
        mRinions.update();
        for (size_t i = 0; i < mJoints.size(); ++i) mJoints[i].update(mStates[i], time, mDuration, this);
    }
    void onUpdate(float time) { applyKeyframes(std::fmod(time, mDuration)); }

    const rinions::Motion &rinionsMotion() const { return mRinions; }
    const std::vector<JointMotion> &joints() const { return mJoints; }
    const std::vector<JointState> &states() const { return mStates; }

private:
    std::string mID;
    rinions::Motion mRinions; // guide step 1: the member
    float mDuration = 1.f;
    std::vector<JointMotion> mJoints;
    std::vector<JointState> mStates;
};

void JointMotion::update(JointState &state, float time, float duration, const KeyframeMotion *owner) {
    const rinions::Motion *ext = owner ? &owner->rinionsMotion() : nullptr;
    float v[4];
    // the three blocks, each: shared memory if it has the value, else the curve as before
    if ((state.usage & SCALE) && scaleCurve.numKeys) {
        state.keyScale = scaleCurve.getValue(time, duration);
        state.scaleFromShm = ext && ext->scale(rinionsSlot, v);
        state.scale = state.scaleFromShm ? Vec3{v[0], v[1], v[2]} : state.keyScale;
    }
    if ((state.usage & ROT) && rotationCurve.numKeys) {
        state.keyRotation = rotationCurve.getValue(time, duration);
        state.rotFromShm = ext && ext->rotation(rinionsSlot, v);
        state.rotation = state.rotFromShm ? Quat{v[0], v[1], v[2], v[3]} : state.keyRotation;
    }
    if ((state.usage & POS) && positionCurve.numKeys) {
        state.keyPosition = positionCurve.getValue(time, duration);
        state.posFromShm = ext && ext->position(rinionsSlot, v);
        state.position = state.posFromShm ? Vec3{v[0], v[1], v[2]} : state.keyPosition;
    }
}

// The dummy animation of the test: 17 of the 19 viewer joints (no mWristLeft, no
// mAnkleRight) plus two joints the reader does not know (mSkull, mFootLeft).
const char *const ANIMATED[] = {
    "mPelvis", "mTorso", "mChest", "mNeck", "mHead", "mCollarLeft", "mShoulderLeft", "mElbowLeft",
    "mCollarRight", "mShoulderRight", "mElbowRight", "mWristRight", "mHipLeft", "mKneeLeft",
    "mAnkleLeft", "mHipRight", "mKneeRight", "mSkull", "mFootLeft",
};

double now() { return rinions::monotonicSeconds(); }

void printFrame(const KeyframeMotion &m) {
    const rinions::Motion &r = m.rinionsMotion();
    std::printf("{\"state\":%d,\"channel\":%d,\"joints\":{", r.state(), r.channel());
    for (size_t i = 0; i < m.joints().size(); ++i) {
        const JointMotion &jm = m.joints()[i];
        const JointState &st = m.states()[i];
        std::printf("%s\"%s\":{\"r\":[%.9g,%.9g,%.9g,%.9g],\"rs\":%d,\"kr\":[%.9g,%.9g,%.9g,%.9g]", i ? "," : "",
                    jm.jointName.c_str(), st.rotation.x, st.rotation.y, st.rotation.z, st.rotation.w,
                    st.rotFromShm ? 1 : 0, st.keyRotation.x, st.keyRotation.y, st.keyRotation.z,
                    st.keyRotation.w);
        if (jm.usage & POS)
            std::printf(",\"p\":[%.9g,%.9g,%.9g],\"ps\":%d,\"kp\":[%.9g,%.9g,%.9g]", st.position.x, st.position.y,
                        st.position.z, st.posFromShm ? 1 : 0, st.keyPosition.x, st.keyPosition.y, st.keyPosition.z);
        if (jm.usage & SCALE)
            std::printf(",\"s\":[%.9g,%.9g,%.9g],\"ss\":%d", st.scale.x, st.scale.y, st.scale.z,
                        st.scaleFromShm ? 1 : 0);
        std::printf("}");
    }
    std::printf("}}\n");
}

// Frames of tests/viewer/frame_writer.c: rotation (k, segment, -k, 1), position (k, segment, .5).
bool consistent(const KeyframeMotion &m) {
    bool have = false;
    float k = 0;
    for (size_t i = 0; i < m.joints().size(); ++i) {
        const JointMotion &jm = m.joints()[i];
        const JointState &st = m.states()[i];
        if (!st.rotFromShm) continue;
        float seg = static_cast<float>(rv_slot_segment(jm.rinionsSlot));
        if (!have) { k = st.rotation.x; have = true; }
        if (st.rotation.x != k || st.rotation.y != seg || st.rotation.z != -k || st.rotation.w != 1.f) return false;
        if (st.posFromShm && (st.position.x != k || st.position.y != seg || st.position.z != 0.5f)) return false;
    }
    return true;
}

} // namespace

int main(int argc, char **argv) {
    if (argc < 2) {
        std::fprintf(stderr, "usage: keyframe_harness UUID [STALE_SECONDS]\n");
        return 2;
    }
    if (argc > 2) rinions::Source::shared().setStaleSeconds(std::atof(argv[2]));
    KeyframeMotion motion(argv[1]);
    unsigned usage_index = 0;
    for (const char *name : ANIMATED) {
        unsigned usage = ROT;
        if (!std::strcmp(name, "mPelvis") || !std::strcmp(name, "mHead")) usage |= POS;
        if (!std::strcmp(name, "mChest")) usage |= SCALE;
        motion.addJoint(name, usage, static_cast<int>(usage_index++));
    }
    const float frameTime = 1.f / 30.f;
    long frameNo = 0;
    char line[128];
    std::printf("ready\n");
    std::fflush(stdout);
    while (std::fgets(line, sizeof line, stdin)) {
        double seconds = 0;
        long count = 0;
        if (!std::strncmp(line, "joints", 6)) {
            std::printf("{");
            for (int s = 0; s < RV_JOINT_COUNT; ++s)
                std::printf("%s\"%s\":%d", s ? "," : "", rv_slot_name(s), rv_slot_segment(s));
            std::printf("}\n");
        } else if (!std::strncmp(line, "frame", 5)) {
            motion.onUpdate(frameTime * static_cast<float>(frameNo++));
            printFrame(motion);
        } else if (std::sscanf(line, "loop %lf", &seconds) == 1) {
            long frames = 0, torn = 0, distinct = 0, counts[4] = {0, 0, 0, 0};
            float last = -1;
            double end = now() + seconds;
            while (now() < end) {
                motion.onUpdate(frameTime * static_cast<float>(frameNo++));
                ++frames;
                counts[motion.rinionsMotion().state() & 3]++;
                if (!consistent(motion)) ++torn;
                float k = motion.states()[0].rotation.x;
                if (motion.states()[0].rotFromShm && k != last) { ++distinct; last = k; }
            }
            std::printf("{\"frames\":%ld,\"off\":%ld,\"live\":%ld,\"busy\":%ld,\"stale\":%ld,\"torn\":%ld,"
                        "\"distinct\":%ld}\n", frames, counts[RV_STATE_OFF], counts[RV_STATE_LIVE],
                        counts[RV_STATE_BUSY], counts[RV_STATE_STALE], torn, distinct);
        } else if (std::sscanf(line, "bench %ld", &count) == 1 && count > 0) {
            // The reader's own per-frame cost: update() plus the 19 joints' lookups, in
            // batches of 100 frames sharing one clock reading (the viewer has its frame
            // time anyway).  The fastest batch is the cost without preemption by other
            // processes; the median batch includes it.
            rinions::Motion reader(argv[1]);
            float v[4], sink = 0;
            int state = 0;
            const long batch = 100;
            std::vector<double> perFrame;
            using clock = std::chrono::steady_clock;
            for (long done = 0; done < count; done += batch) {
                double t = now();
                auto t0 = clock::now();
                for (long i = 0; i < batch; ++i) {
                    state = reader.update(t);
                    for (int s = 0; s < RV_JOINT_COUNT; ++s) {
                        if (reader.rotation(s, v)) sink += v[0];
                        if (reader.position(s, v)) sink += v[1];
                    }
                }
                perFrame.push_back(std::chrono::duration<double, std::nano>(clock::now() - t0).count() / batch);
            }
            std::sort(perFrame.begin(), perFrame.end());
            std::printf("{\"ns_per_frame\":%.1f,\"ns_median\":%.1f,\"state\":%d,\"sink\":%d}\n", perFrame.front(),
                        perFrame[perFrame.size() / 2], state, sink != 0 ? 1 : 0);
        } else if (!std::strncmp(line, "quit", 4)) {
            break;
        } else {
            std::printf("{\"error\":\"unknown command\"}\n");
        }
        std::fflush(stdout);
    }
    return 0;
}
