// What every driver interface completes with, and the Boost.Asio pieces they use.
//
// Driver operations are C++20 coroutines (asio::awaitable) that complete with a
// std::error_code of the drivers category (error.hpp), and a value where there is one.
// They never throw for device faults; exceptions are for programming errors only.
#pragma once

// boost/asio/awaitable.hpp uses std::exchange without including <utility> (Boost 1.74, g++ 12).
#include <utility>

#include <boost/asio/any_io_executor.hpp>
#include <boost/asio/awaitable.hpp>
#include <system_error>

#include "compass/drivers/error.hpp"

namespace compass::drivers {

namespace asio = boost::asio;

/// A value, or the error that prevented it. `value` is meaningful only when `!error`.
template <class T>
struct Result {
  std::error_code error;
  T value{};

  bool ok() const noexcept { return !error; }
  explicit operator bool() const noexcept { return ok(); }
};

}  // namespace compass::drivers
