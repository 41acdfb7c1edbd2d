// PrintJob::run_for_host: another host (OctoPrint with the bridge plugin) streams the file and runs the scan
// blocks through its own link. The job hands it the blocks (host_blocks_for), and answers its calls as they come
// through the HostChannel: a block begins, a snapshot position to check and capture at, a block is done (what
// the host does next: continue, pause, stop), the print has finished.
#include <algorithm>

#include "layerscan/gcode/parser.h"
#include "layerscan/printer/marlin_line.h"
#include "print_job_impl.h"

namespace layerscan::daemon {
namespace {

// The planned snapshot position as M114 will report it (logical: the bed position less the file's G92 offset),
// to the block's 0.001 mm: what the host is asked to reach and the job checks M114 against.
Eigen::Vector3d marker_position(const gcode::ScanStep& step, const gcode::ScanBlock& block) {
  const auto written = [](double mm) { return std::stod(gcode::format_fixed(mm, 3)); };
  const std::array<double, 3>& offset = block.coordinate_offset_mm;
  return {written(step.nozzle_mm[0] - offset[0]), written(step.nozzle_mm[1] - offset[1]),
          written(block.scan_z_mm - offset[2])};
}

// A block as the host sends it: the planner's lines between its markers; each "@layerscan snapshot" marker ends a
// step (the block's steps, in order), the "@layerscan end" marker the return to the print.
HostScanBlock host_block_for(const gcode::PlannedScan& scan) {
  HostScanBlock block;
  block.layer = scan.layer;
  block.before_line = scan.before_line;
  block.z_mm = scan.layer_z_mm;
  const std::array<double, 3>& offset = scan.block.coordinate_offset_mm;
  block.coordinate_offset_mm = {offset[0], offset[1], offset[2]};
  std::vector<std::string> pending;
  for (const std::string& line : scan.block.lines) {
    if (line.rfind("@layerscan snapshot", 0) == 0 && block.steps.size() < scan.block.steps.size()) {
      const gcode::ScanStep& planned = scan.block.steps[block.steps.size()];
      HostScanBlock::Step step;
      step.commands = std::move(pending);
      step.step = planned.index;
      step.position_mm = marker_position(planned, scan.block);
      block.steps.push_back(std::move(step));
      pending.clear();
    } else if (line.rfind("@layerscan end", 0) == 0) {
      block.finish = std::move(pending);
      pending.clear();
    } else {
      std::string command = printer::strip_gcode_comment(line);
      if (!command.empty() && command.front() != '@') pending.push_back(std::move(command));
    }
  }
  return block;
}

// One host-driven print, followed from the job thread.
class HostRun {
 public:
  HostRun(PrintJob::Impl& job, HostChannel& channel, printer::Camera& camera, JobControl& control)
      : job_(job), channel_(channel), camera_(camera), control_(control) {}

  PrintJobResult run() {
    job_.set_state(JobState::kPrinting, "the host prints; layerscan scans between layers");
    while (!finished_) {
      std::optional<HostChannel::Pending> pending = channel_.next(std::chrono::milliseconds(200));
      if (!pending) {
        if (!keep_waiting()) break;
        continue;
      }
      HostReply reply;
      try {
        reply = answer(pending->event);
      } catch (const std::exception& error) {
        reply = {500, error.what(), HostAction::kContinue, ""};
      }
      pending->reply->set_value(reply);
    }
    channel_.close();
    if (job_.state != JobState::kFailed) {
      if (control_.stop) {
        job_.state = JobState::kStopped;
        if (job_.message.empty() || job_.message == kCancelAsked) {
          job_.message = stop_told_ ? "stopped: the host was told to stop" : "stopped on request";
        }
      } else {
        job_.state = JobState::kFinished;
        job_.message.clear();
      }
    }
    return job_.conclude(seconds_since(started_), layers_printed_);
  }

 private:
  static constexpr const char* kCancelAsked = "cancel asked: the host stops at its next scan";

  // No call for a while: false once the channel is closed (the job ends without the host's finish).
  bool keep_waiting() {
    if (channel_.closed()) {
      job_.message =
          "ended before the host finished the print (the service stopped, or the host started another print)";
      control_.stop = true;
      return false;
    }
    if (control_.stop && !stop_told_ && job_.state != JobState::kStopping) {
      job_.set_state(JobState::kStopping, kCancelAsked);
    }
    return true;
  }

  HostReply answer(const HostEvent& event) {
    switch (event.kind) {
      case HostEvent::Kind::kBegin:
        return on_begin(event);
      case HostEvent::Kind::kCapture:
        return on_capture(event);
      case HostEvent::Kind::kScanDone:
        return on_scan_done(event);
      case HostEvent::Kind::kFinish:
        return on_finish(event);
    }
    return {};
  }

  const HostScanBlock* find_block(const ScanLayer& layer) const {
    for (const HostScanBlock& candidate : job_.host_blocks) {
      if (candidate.layer == layer) return &candidate;
    }
    return nullptr;
  }

  static HostReply no_block(const ScanLayer& layer) {
    return {404, "no scan block is planned for the " + layer.label(), HostAction::kContinue, ""};
  }

  // The block for `layer` is under way (from its first call on).
  void begin_block(const ScanLayer& layer) {
    if (block_.layer == layer) return;
    block_ = BlockTally{};
    block_.layer = layer;
    block_.started = Clock::now();
    block_.estimated_s = job_.estimated_scan_s(layer);
    if (!layer.is_reference()) layers_printed_ = layer.index() + 1;
    job_.reached_layer(layer);
    if (job_.state == JobState::kPaused) job_.set_state(JobState::kPrinting, "resumed by the host");
  }

  HostReply on_begin(const HostEvent& event) {
    if (!find_block(event.layer)) return no_block(event.layer);
    begin_block(event.layer);
    return {};
  }

  HostReply on_capture(const HostEvent& event) {
    const HostScanBlock* planned = find_block(event.layer);
    const auto step = planned ? std::find_if(planned->steps.begin(), planned->steps.end(),
                                             [&](const HostScanBlock::Step& s) { return s.step == event.step; })
                              : std::vector<HostScanBlock::Step>::const_iterator{};
    if (!planned || step == planned->steps.end()) {
      return {404, "no snapshot " + std::to_string(event.step) + " is planned for the " + event.layer.label(),
              HostAction::kContinue, ""};
    }
    begin_block(event.layer);
    ++block_.frames;
    job_.position_watch.step(event.position_mm, step->position_mm);
    std::string problem = position_problem(event.position_mm, step->position_mm, job_.settings.position_tolerance_mm);
    const bool position_wrong = !problem.empty();
    if (problem.empty()) {
      problem = job_.capture(camera_, event.layer, event.step, event.position_mm + planned->coordinate_offset_mm);
    }
    block_.note(problem);
    if (problem.empty()) return {};
    return {position_wrong ? 409 : 503, problem, HostAction::kContinue, ""};
  }

  // The block is done: hand it to the worker, and tell the host what to do now, from what is known (the worker
  // may still be inspecting this layer).
  HostReply on_scan_done(const HostEvent& event) {
    if (!find_block(event.layer)) return no_block(event.layer);
    begin_block(event.layer);
    if (job_.hooks.scan_taken) job_.hooks.scan_taken(event.layer);
    job_.worker->push(block_.end());
    block_ = BlockTally{};
    if (const auto alert = job_.position_watch.end_block(event.layer)) job_.raise_alert(*alert);
    const bool position_error = std::exchange(job_.alert_pending, false);
    const bool defect = job_.worker->take_defect_found() || position_error;
    const bool stop_for_defect = defect && job_.settings.on_defect == OnDefect::kStop;
    const bool pause_for_defect = defect && job_.settings.on_defect == OnDefect::kPause;
    HostReply reply;
    if (control_.stop || stop_for_defect) {
      reply.action = HostAction::kStop;
      reply.message = control_.stop ? "cancelled in layerscan"
                                    : (position_error ? "stopped on a position error" : "stopped on a defect");
      control_.stop = true;
      stop_told_ = true;
      job_.set_state(JobState::kStopping, reply.message);
    } else if (control_.pause.exchange(false) || pause_for_defect) {
      reply.action = HostAction::kPause;
      reply.message = pause_for_defect
                          ? std::string(position_error ? "paused on a position error" : "paused on a defect") +
                                "; resume in the host to continue"
                          : "paused in layerscan; resume in the host to continue";
      job_.set_state(JobState::kPaused, reply.message);
    }
    return reply;
  }

  HostReply on_finish(const HostEvent& event) {
    finished_ = true;
    if (event.state == HostState::kCancelled || event.state == HostState::kStopped) {
      control_.stop = true;
      job_.message = event.message.empty() ? "cancelled in the host" : event.message;
    } else if (event.state == HostState::kFailed) {
      job_.state = JobState::kFailed;
      job_.message = event.message.empty() ? "the host reported the print failed" : event.message;
    }
    return {};
  }

  PrintJob::Impl& job_;
  HostChannel& channel_;
  printer::Camera& camera_;
  JobControl& control_;
  Clock::time_point started_ = Clock::now();
  BlockTally block_;  // the block the host is running, and what went wrong in it so far
  int layers_printed_ = 0;
  bool stop_told_ = false;  // the host was told to stop; it finishes the print on its side
  bool finished_ = false;   // the host's finish came
};

}  // namespace

std::vector<HostScanBlock> host_blocks_for(const std::vector<gcode::PlannedScan>& scans) {
  std::vector<HostScanBlock> blocks;
  blocks.reserve(scans.size());
  for (const gcode::PlannedScan& scan : scans) blocks.push_back(host_block_for(scan));
  return blocks;
}

PrintJobResult PrintJob::run_for_host(HostChannel& channel, printer::Camera& camera, JobControl& control) {
  impl_->start(camera);
  HostRun run(*impl_, channel, camera, control);
  return run.run();
}

}  // namespace layerscan::daemon
