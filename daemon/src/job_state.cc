// The names of the job's and the host's states: the only place they are spelled.
#include "layerscan/daemon/job_state.h"

#include "layerscan/common/enum_names.h"

namespace layerscan::daemon {
namespace {

constexpr EnumNames<OnDefect, 3> kOnDefectNames{{{
    {OnDefect::kContinue, "continue"},
    {OnDefect::kPause, "pause"},
    {OnDefect::kStop, "stop"},
}}};

constexpr EnumNames<JobState, 9> kJobStateNames{{{
    {JobState::kStarting, "starting"},
    {JobState::kConnecting, "connecting"},
    {JobState::kPrinting, "printing"},
    {JobState::kPausing, "pausing"},
    {JobState::kPaused, "paused"},
    {JobState::kStopping, "stopping"},
    {JobState::kFinished, "finished"},
    {JobState::kStopped, "stopped"},
    {JobState::kFailed, "failed"},
}}};

constexpr EnumNames<HostState, 4> kHostStateNames{{{
    {HostState::kFinished, "finished"},
    {HostState::kCancelled, "cancelled"},
    {HostState::kStopped, "stopped"},
    {HostState::kFailed, "failed"},
}}};

constexpr EnumNames<HostAction, 3> kHostActionNames{{{
    {HostAction::kContinue, "continue"},
    {HostAction::kPause, "pause"},
    {HostAction::kStop, "stop"},
}}};

static_assert(kOnDefectNames.one_to_one() && kJobStateNames.one_to_one() && kHostStateNames.one_to_one() &&
              kHostActionNames.one_to_one());

}  // namespace

std::string_view to_string(OnDefect on_defect) { return kOnDefectNames.name(on_defect); }
std::optional<OnDefect> parse_on_defect(std::string_view text) { return kOnDefectNames.value(text); }

std::string_view to_string(JobState state) { return kJobStateNames.name(state); }
std::optional<JobState> parse_job_state(std::string_view text) { return kJobStateNames.value(text); }

std::string_view to_string(HostState state) { return kHostStateNames.name(state); }
std::optional<HostState> parse_host_state(std::string_view text) { return kHostStateNames.value(text); }

std::string_view to_string(HostAction action) { return kHostActionNames.name(action); }

}  // namespace layerscan::daemon
