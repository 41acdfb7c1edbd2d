// The names of the job's and the host's states: what the API, the job folder and the bridge plugin read.
#include "layerscan/daemon/job_state.h"

#include <catch2/catch.hpp>

using namespace layerscan::daemon;

TEST_CASE("job states: every state has its API name, and the names read back", "[job_state]") {
  const std::pair<JobState, const char*> names[] = {
      {JobState::kStarting, "starting"}, {JobState::kConnecting, "connecting"}, {JobState::kPrinting, "printing"},
      {JobState::kPausing, "pausing"},   {JobState::kPaused, "paused"},         {JobState::kStopping, "stopping"},
      {JobState::kFinished, "finished"}, {JobState::kStopped, "stopped"},       {JobState::kFailed, "failed"}};
  for (const auto& [state, name] : names) {
    CHECK(to_string(state) == name);
    CHECK(parse_job_state(name) == state);
  }
  CHECK(parse_job_state("running") == std::nullopt);  // the report's state while a job runs, not a job state
}

TEST_CASE("job states: on_defect, the host's end of a print and what it is told", "[job_state]") {
  CHECK(parse_on_defect("continue") == OnDefect::kContinue);
  CHECK(parse_on_defect("pause") == OnDefect::kPause);
  CHECK(parse_on_defect("stop") == OnDefect::kStop);
  CHECK(parse_on_defect("Stop") == std::nullopt);
  CHECK(to_string(OnDefect::kPause) == "pause");
  CHECK(parse_host_state("finished") == HostState::kFinished);
  CHECK(parse_host_state("cancelled") == HostState::kCancelled);
  CHECK(parse_host_state("stopped") == HostState::kStopped);
  CHECK(parse_host_state("failed") == HostState::kFailed);
  CHECK(parse_host_state("done") == std::nullopt);
  CHECK(to_string(HostState::kCancelled) == "cancelled");
  CHECK(to_string(HostAction::kContinue) == "continue");
  CHECK(to_string(HostAction::kPause) == "pause");
  CHECK(to_string(HostAction::kStop) == "stop");
}
