// The states of a monitoring job and of a host's print, as values; their names (the strings the API, the job
// folder's report and the bridge plugin use) come from one table per enum, in job_state.cc.
#pragma once

#include <optional>
#include <string>
#include <string_view>

namespace layerscan::daemon {

// What to do when a layer shows a defect ("continue", "pause", "stop").
enum class OnDefect { kContinue, kPause, kStop };
std::string_view to_string(OnDefect on_defect);
std::optional<OnDefect> parse_on_defect(std::string_view text);

// Where a job is. kPausing is never a job's own state: the API reports it for a printing job asked to pause that
// has not reached its next scan step yet.
enum class JobState {
  kStarting,    // "starting": being prepared (the service's record before the job thread runs)
  kConnecting,  // "connecting": opening the printer link
  kPrinting,    // "printing"
  kPausing,     // "pausing"
  kPaused,      // "paused": parked above the print, waiting
  kStopping,    // "stopping": a stop was asked or decided; the head is being taken off the part
  kFinished,    // "finished"  } how a job ends
  kStopped,     // "stopped"   }
  kFailed,      // "failed"    }
};
std::string_view to_string(JobState state);
std::optional<JobState> parse_job_state(std::string_view text);

// How a host (the bridge plugin) says its print ended.
enum class HostState { kFinished, kCancelled, kStopped, kFailed };
std::string_view to_string(HostState state);
std::optional<HostState> parse_host_state(std::string_view text);

// What the job tells the host after a scan block ("continue", "pause", "stop").
enum class HostAction { kContinue, kPause, kStop };
std::string_view to_string(HostAction action);

}  // namespace layerscan::daemon
