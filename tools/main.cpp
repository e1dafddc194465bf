// The `riskstar` command line: plan, solve, render, generate, dataset, eval, wind (see README.md).
#include <cstdio>
#include <exception>
#include <string>
#include <vector>

#include "engine/errors.h"
#include "tools/command.h"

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
}  // namespace riskstar

int main(int argc, char** argv) {
  CLI::App app{"riskstar: shortest risk-constrained drone paths on grid risk maps (ASD A*)"};
  app.require_subcommand(1);
  app.set_version_flag("--version", "riskstar " RISKSTAR_VERSION);
  for (const auto& setup : riskstar::registry()) setup(app);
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
  } catch (const std::exception& error) {
    std::fprintf(stderr, "riskstar: internal error: %s\n", riskstar::printable_text(error.what()).c_str());
    return 1;
  }
  return 0;
}
