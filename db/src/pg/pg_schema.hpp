// Schema of the line store in PostgreSQL and its migrations, private to db/.
#pragma once

#include "libpq.hpp"

namespace compass::db::pg::detail {

/// Checks that the database holds a line store of a version this build reads: an older one is
/// migrated and an empty database gets the current schema when `writable` (one transaction,
/// under an advisory lock, so concurrent writers create it once); otherwise PgError
/// (foreign_database, schema_too_new, no_line_store). Returns the schema version.
int ensure_schema(Connection& c, bool writable);

}  // namespace compass::db::pg::detail
