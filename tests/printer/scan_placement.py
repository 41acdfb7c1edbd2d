"""Did every scan block run where the daemon planned it? Checked on the printer's side, for any host path (the
OctoPrint bridge in the stand-in or in a real OctoPrint, printcore, the proxy): the virtual printer's executed log
(`layerscan virtual-printer --executed-log`) must be the file's commands with each block inserted before its
planned line, and each frame its camera served (`--capture-log`) must be taken with the head at rest at the
step's planned position, after that step's M114 and before the next command of the block.

Lines are the daemon's physical lines (1-based, ended by \\n), as `before_line` in daemon/web/API.md.
"""
import re

# What hosts send of their own accord, with line numbers: line-number resets (M110), OctoPrint's hello and
# capability probes on connecting (M115, M21, M155/M154 auto-report intervals), temperature and SD polls (M105,
# M27), the busy interval (M113). Slicer files carry none of these; filtered from both sides alike anyway.
_HOST_OWN = re.compile(r"^(M105|M113 S\d+|M110( N-?\d+)?|M115|M21|M27( S\d+)?|M15[45] S\d+)$")


def strip_comment(line):
    """What a host sends of a file line: the text before an unescaped ';', stripped (OctoPrint's
    process_gcode_line, printcore's and the daemon's for files without parenthesised comments)."""
    escaped = False
    for index, char in enumerate(line):
        if char == ";" and not escaped:
            return line[:index].strip()
        escaped = char == "\\" and not escaped
    return line.strip()


def file_commands(path):
    """[(physical line, command)] for every line that holds a command."""
    commands = []
    with open(path, "rb") as source:
        for number, raw in enumerate(source, start=1):
            text = raw.decode("utf-8-sig" if number == 1 else "utf-8", "replace")
            command = strip_comment(text)
            if command:
                commands.append((number, command))
    return commands


def block_commands(block, steps=None):
    """What a host sends for a scan block (GET .../scans/{layer}): each step's commands + M400 + M114 (the first
    `steps` steps), then `finish`."""
    commands = []
    for step in block["steps"][:steps]:
        commands += list(step["commands"]) + ["M400", "M114"]
    return commands + list(block["finish"])


def expected_stream(path, blocks, partial=None):
    """The file's commands with each block before the first command at or after its `before_line` (blocks past
    the last command at the end). `blocks`: {layer: block}; `partial`: {layer: steps} for blocks cut short."""
    partial = partial or {}
    pending = sorted(blocks.values(), key=lambda block: (int(block["before_line"]), int(block["layer"])))
    stream = []
    for number, command in file_commands(path):
        while pending and int(pending[0]["before_line"]) <= number:
            block = pending.pop(0)
            stream += block_commands(block, partial.get(block["layer"]))
        stream.append(command)
    for block in pending:
        stream += block_commands(block, partial.get(block["layer"]))
    return stream


def without_host_commands(commands):
    """Drops what a host sends of its own accord (see _HOST_OWN)."""
    return [command for command in commands if not _HOST_OWN.match(command)]


def first_difference(got, want):
    """None, or where two command lists first differ."""
    for index in range(max(len(got), len(want))):
        a = got[index] if index < len(got) else None
        b = want[index] if index < len(want) else None
        if a != b:
            context = got[max(0, index - 3):index + 3]
            return "at command {}: executed {!r}, expected {!r} ({} executed, {} expected; executed around it: {})".format(
                index, a, b, len(got), len(want), context)
    return None


def check_stream(executed_log, path, blocks, trailing=()):
    """None, or the first difference between the executed log's host commands (those sent with a line number)
    and the file with its blocks; `trailing`: what the host adds after the file (OctoPrint's M400)."""
    executed = without_host_commands([entry["command"] for entry in executed_log if entry.get("line") is not None])
    want = without_host_commands(expected_stream(path, blocks) + list(trailing))
    return first_difference(executed, want)


def check_captures(executed_log, capture_log, blocks, tolerance_mm=0.01):
    """[problems]: for each step of each block, in order, one frame taken after the step's M114 ran and before
    the block's next command, with the head at rest at the step's snapshot position. Frames that a block did not
    ask for (none expected) are problems too."""
    commands = [(entry["index"], entry["command"]) for entry in executed_log if entry.get("line") is not None]
    ordered = sorted(blocks.values(), key=lambda block: (int(block["before_line"]), int(block["layer"])))
    problems = []
    frames = list(capture_log)
    cursor = 0  # position in `commands`
    for block in ordered:
        name = "reference" if int(block["layer"]) < 0 else "layer {}".format(block["layer"])
        for number, step in enumerate(block["steps"]):
            sequence = list(step["commands"]) + ["M400", "M114"]
            span = _find_sequence(commands, sequence, cursor)
            if span is None:
                problems.append("{} step {}: its commands were never executed in order".format(name, number))
                return problems
            m114_index = commands[span[1] - 1][0]
            cursor = span[1]
            later = [index for index, command in commands[cursor:] if not _HOST_OWN.match(command)]
            next_index = later[0] if later else float("inf")
            taken = [frame for frame in frames if m114_index <= frame["after_command"] < next_index]
            if len(taken) != 1:
                problems.append("{} step {}: {} frames between its M114 (command {}) and the next command".format(
                    name, number, len(taken), m114_index))
                continue
            frame = taken[0]
            frames.remove(frame)
            snapshot = step["snapshot"]
            # Snapshots are logical (M114) positions; the capture log has the head's bed position.
            offset = dict(zip("xyz", block.get("coordinate_offset_mm", [0.0, 0.0, 0.0])))
            off = max(abs(frame[axis] - float(snapshot[axis]) - float(offset[axis])) for axis in "xyz")
            if off > tolerance_mm:
                problems.append("{} step {}: head at ({:.3f}, {:.3f}, {:.3f}), planned ({}, {}, {}) + offset ({}, {}, {})"
                                .format(name, number, frame["x"], frame["y"], frame["z"], snapshot["x"], snapshot["y"],
                                        snapshot["z"], offset["x"], offset["y"], offset["z"]))
            if frame.get("moving"):
                problems.append("{} step {}: the head was still moving".format(name, number))
    if frames:
        problems.append("{} frames taken outside every block's steps (first after command {})".format(
            len(frames), frames[0]["after_command"]))
    return problems


def _find_sequence(commands, sequence, start):
    """(begin, end) of the first run of `sequence` in `commands` from `start`, host commands in between allowed;
    `end` is one past its last command. None when it never runs."""
    for begin in range(start, len(commands)):
        if commands[begin][1] != sequence[0]:
            continue
        at, matched = begin, 0
        while at < len(commands) and matched < len(sequence):
            if commands[at][1] == sequence[matched]:
                matched += 1
            elif not _HOST_OWN.match(commands[at][1]):
                break
            at += 1
        if matched == len(sequence):
            return begin, at
    return None
