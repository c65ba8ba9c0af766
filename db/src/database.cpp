// The run store is being built (issue 4).
namespace compass::db {}
