// Subcommands of `riskstar` register themselves here, one cmd_*.cpp file each.
#pragma once

#include <functional>

#include <CLI/CLI.hpp>

namespace riskstar {

// Adds a subcommand to the root app: the function calls root.add_subcommand(...) and sets its
// callback. Errors inside callbacks are thrown: InputError exits 2 with its message on stderr.
using CommandSetup = std::function<void(CLI::App& root)>;

// Call from a file-scope initializer: `static const bool registered = register_command(...);`.
bool register_command(CommandSetup setup);

}  // namespace riskstar
