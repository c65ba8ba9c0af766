// Writer process of the crash tests: records the positions of one run of a unit into a store,
// resuming the unit's unfinished run if there is one, and marks the run completed.
//
//   test_db_writer DB SERIAL CALIBRATION_POSITIONS VERIFICATION_POSITIONS SAMPLES_PER_POSITION
//                  [group] [wait-fd=N]
//
// Sample values are test::expected_sample(), so the test can check every stored value. It
// prints "run N" once the run is begun, "pos PHASE INDEX" after each committed position and
// "done" once the run is completed. With "group", every position is handed to a RecordWriter at
// once (groups of at most four positions per commit) and "pos" is printed by its completion.
#include <cstdio>
#include <cstdlib>
#include <exception>
#include <set>
#include <string>

#include <unistd.h>

#include "compass/db/record_writer.hpp"
#include "compass/db/run_store.hpp"
#include "test_support.hpp"

int main(int argc, char** argv) {
  using namespace compass::db;
  bool group = false;
  int wait_fd = -1;
  bool usage = argc < 6;
  for (int i = 6; i < argc; ++i) {
    const std::string flag = argv[i];
    if (flag == "group") {
      group = true;
    } else if (flag.rfind("wait-fd=", 0) == 0) {
      wait_fd = std::atoi(flag.c_str() + 8);
    } else {
      usage = true;
    }
  }
  if (usage) {
    std::fprintf(stderr, "usage: %s DB SERIAL CAL_POSITIONS VER_POSITIONS SAMPLES [group] [wait-fd=N]\n", argv[0]);
    return 2;
  }
  if (wait_fd >= 0) {
    char c = 0;
    while (::read(wait_fd, &c, 1) > 0) {
    }
    ::close(wait_fd);
  }
  try {
    const std::string serial = argv[2];
    const int counts[2] = {std::atoi(argv[3]), std::atoi(argv[4])};
    const int samples = std::atoi(argv[5]);
    auto store = RunStore::open(argv[1]);
    store.mark_running_interrupted(serial);  // any running run of this unit died with its writer
    RunId run = 0;
    if (auto unfinished = store.find_unfinished_run(serial)) {
      run = unfinished->id;
      store.set_run_state(run, RunState::running);
      store.record_event({0, run, 0, EventLevel::info, "resume", "writer restarted"});
    } else {
      run = test::begin_test_run(store, serial);
    }
    std::printf("run %lld\n", static_cast<long long>(run));
    std::fflush(stdout);
    const ResumePoint rp = store.resume_point(run);
    const std::set<std::int32_t> done[2] = {{rp.calibration_indices.begin(), rp.calibration_indices.end()},
                                            {rp.verification_indices.begin(), rp.verification_indices.end()}};
    if (group) {
      RecordWriter::Options options;
      options.max_records_per_commit = 4;
      RecordWriter writer(store, options);
      for (int ph = 0; ph < 2; ++ph) {
        const Phase phase = ph == 0 ? Phase::calibration : Phase::verification;
        for (int i = 0; i < counts[ph]; ++i)
          if (!done[ph].count(i))
            writer.submit(run, test::expected_position(phase, i, samples), [ph, i](std::exception_ptr error, PositionId) {
              if (error) {  // the test sees the exit status
                std::fprintf(stderr, "test_db_writer: position %d %d not recorded\n", ph, i);
                std::_Exit(1);
              }
              std::printf("pos %d %d\n", ph, i);  // durable
              std::fflush(stdout);
            });
      }
      writer.flush();
    } else {
      for (int ph = 0; ph < 2; ++ph) {
        const Phase phase = ph == 0 ? Phase::calibration : Phase::verification;
        for (int i = 0; i < counts[ph]; ++i)
          if (!done[ph].count(i)) {
            store.record_position(run, test::expected_position(phase, i, samples));
            std::printf("pos %d %d\n", ph, i);  // committed
            std::fflush(stdout);
          }
      }
    }
    store.set_run_state(run, RunState::completed);
    std::printf("done\n");
    return 0;
  } catch (const std::exception& e) {
    std::fprintf(stderr, "test_db_writer: %s\n", e.what());
    return 1;
  }
}
