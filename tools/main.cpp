// The `riskstar` command line: plan, solve, render, generate, dataset, eval, wind (see README.md).
#include <cstdio>
#include <exception>
#include <iostream>
#include <new>
#include <string>
#include <vector>

#include "engine/errors.h"
#include "tools/command.h"
#include "tools/out_of_memory.h"

namespace riskstar {
namespace {
std::vector<CommandSetup>& registry() {
  static std::vector<CommandSetup> commands;
  return commands;
}
}  // namespace

bool register_command(CommandSetup setup) {
  registry().push_back(std::move(setup));
  return true;
}

namespace {
// CLI11 reads an empty value as 0 for a number (--initial-safety '' planned at safety 0) and as
// "not given" for a file name (--svg '' wrote nothing), so an empty argument is refused before
// parsing: one line naming the option. Returns false after printing it.
bool refuse_empty_arguments(int argc, char** argv) {
  for (int i = 1; i < argc; ++i) {
    const std::string argument = argv[i];
    const std::size_t equals = argument.find('=');
    const bool option_with_equals = argument.rfind("--", 0) == 0 && equals != std::string::npos;
    if (!argument.empty() && !(option_with_equals && equals + 1 == argument.size())) continue;
    const std::string option = option_with_equals ? argument.substr(0, equals)
                               : (i > 1 && argv[i - 1][0] == '-') ? std::string(argv[i - 1])
                                                                  : std::string();
    if (option.empty()) {
      std::fprintf(stderr, "riskstar: argument %d is empty; remove it or give a value\n", i);
    } else {
      std::fprintf(stderr, "riskstar: %s was given an empty value; give one (--help lists what "
                   "each option takes)\n", printable_text(option).c_str());
    }
    return false;
  }
  return true;
}

// CLI11's refusals (an option value it cannot convert or that fails a check, a missing or
// unknown option) as one line, like the command's own errors, with where to look; the exit
// code stays CLI11's (100 and up).
std::string one_line_failure(const CLI::App* app, const CLI::Error& error) {
  std::string message = error.what();
  for (char& c : message) {
    if (c == '\n') c = ' ';
  }
  std::string help = "riskstar --help";
  for (const CLI::App* command : app->get_subcommands()) help = "riskstar " + command->get_name() + " --help";
  return "riskstar: " + printable_text(message) + " (" + help + " lists the options)\n";
}
}  // namespace
}  // namespace riskstar

int main(int argc, char** argv) {
  CLI::App app{"riskstar: shortest risk-constrained drone paths on grid risk maps (ASD A*)"};
  app.require_subcommand(1);
  app.set_version_flag("--version", "riskstar " RISKSTAR_VERSION);
  for (const auto& setup : riskstar::registry()) setup(app);
  app.failure_message(riskstar::one_line_failure);
  if (!riskstar::refuse_empty_arguments(argc, argv)) return 2;
  // A mistyped command: CLI11 alone would only say that a subcommand is required.
  if (argc > 1 && argv[1][0] != '-') {
    std::string names;
    bool known = false;
    for (const CLI::App* command : app.get_subcommands([](const CLI::App*) { return true; })) {
      known = known || command->get_name() == argv[1];
      if (!command->get_group().empty())  // hidden ones (infer, for tests) stay unlisted
        names += (names.empty() ? "" : ", ") + command->get_name();
    }
    if (!known) {
      std::fprintf(stderr, "riskstar: unknown command '%s'; the commands are %s (riskstar --help)\n",
                   riskstar::printable_text(argv[1]).c_str(), names.c_str());
      return 2;
    }
  }
  try {
    app.parse(argc, argv);
  } catch (const CLI::ParseError& error) {
    return app.exit(error);
  } catch (const riskstar::InputError& error) {
    std::fprintf(stderr, "riskstar: %s\n", error.what());
    return 2;
  } catch (const std::bad_alloc&) {
    std::string command;
    for (const CLI::App* parsed : app.get_subcommands()) command = parsed->get_name();
    std::fputs(riskstar::out_of_memory_message(command).c_str(), stderr);
    return 1;
  } catch (const std::exception& error) {
    std::fprintf(stderr, "riskstar: internal error: %s\n", riskstar::printable_text(error.what()).c_str());
    return 1;
  }
  // Results printed to a full disk or a closed pipe would otherwise exit 0.
  std::cout.flush();
  if (!std::cout || std::fflush(stdout) != 0 || std::ferror(stdout)) {
    std::fprintf(stderr, "riskstar: writing to standard output failed (disk full or a closed pipe); "
                 "redirect it elsewhere\n");
    return 2;
  }
  return 0;
}
