#include "compass/rig/cli.hpp"

int main(int argc, char** argv) { return compass::rig::run_cli(argc, argv); }
