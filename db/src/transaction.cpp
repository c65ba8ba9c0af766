// Transaction: BEGIN IMMEDIATE for the outermost, a savepoint for a nested one; rolled back
// unless committed. Holds the store's lock for its whole life.
#include <string>

#include "store_impl.hpp"

namespace compass::db {

Transaction::Transaction(RunStore& store) : store_(store) {
  auto& impl = *store_.impl_;
  impl.mutex.lock();
  try {
    impl.require_writable();
    if (impl.depth == 0) {
      impl.run(impl.stmt("BEGIN IMMEDIATE"));
      outermost_ = true;
    } else {
      savepoint_ = impl.depth;
      impl.run(impl.savepoint(savepoint_).open);
    }
  } catch (...) {
    impl.mutex.unlock();
    throw;
  }
  ++impl.depth;
}

void Transaction::commit() {
  auto& impl = *store_.impl_;
  if (done_) throw DbError(DbErrorKind::invalid_state, impl.file() + ": transaction committed twice");
  if (outermost_) {
    impl.run(impl.stmt("COMMIT"));
  } else {
    impl.run(impl.savepoint(savepoint_).release);
  }
  done_ = true;
}

Transaction::~Transaction() {
  auto& impl = *store_.impl_;
  if (!done_) {
    sqlite3* db = impl.conn.get();
    if (!sqlite3_get_autocommit(db)) {  // SQLite may already have rolled back (e.g. on I/O error)
      if (outermost_) {
        sqlite3_exec(db, "ROLLBACK", nullptr, nullptr, nullptr);
      } else {
        const std::string sp = "sp" + std::to_string(savepoint_);
        sqlite3_exec(db, ("ROLLBACK TO " + sp + "; RELEASE " + sp).c_str(), nullptr, nullptr, nullptr);
      }
    }
  }
  --impl.depth;
  impl.mutex.unlock();
}

}  // namespace compass::db
