// The one exception hierarchy for bad input at layerscan's boundaries (files, configs, serial, HTTP).
// Messages name what was wrong and where (file, line, field) so a user can fix it without a debugger.
#pragma once

#include <stdexcept>
#include <string>

namespace layerscan {

// Base of everything layerscan throws for bad input; catch this at the command line and print what().
class Error : public std::runtime_error {
 public:
  using std::runtime_error::runtime_error;
};

// A file could not be read or written, or its content is not what it claims to be.
class FileError : public Error {
 public:
  using Error::Error;
};

// A configuration/profile/calibration value is missing or invalid; the message names file and field.
class ConfigError : public Error {
 public:
  using Error::Error;
};

// An image is missing, unreadable, truncated or of the wrong size; the message names the file.
class ImageError : public FileError {
 public:
  using FileError::FileError;
};

// The data is readable but does not allow the requested computation (no laser line, too few levels, ...).
class DataError : public Error {
 public:
  using Error::Error;
};

// A G-code file or line cannot be handled safely.
class GcodeError : public Error {
 public:
  using Error::Error;
};

// The printer link failed (port, protocol, timeout, firmware halt).
class SerialError : public Error {
 public:
  using Error::Error;
};

// A camera could not be opened or did not deliver a usable frame; the message names the source.
class CameraError : public Error {
 public:
  using Error::Error;
};

}  // namespace layerscan
