// The `riskstar` command line: plan, solve, generate, dataset, eval, wind (see README.md).
#include <cstdio>
#include <exception>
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
  for (const auto& setup : riskstar::registry()) setup(app);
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
