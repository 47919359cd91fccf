// Command validate checks the deployment files with the libraries the real tools are built on, so
// that CI fails on what `kustomize build` and `docker compose config` would refuse:
//
//	validate kustomize DIR    # kustomize's krusty: prints the built manifests (YAML stream)
//	validate compose FILE     # compose-go, the loader of docker compose: prints the resolved model
//
// docker/validate.sh builds it and feeds the manifests to a strict Kubernetes schema validator.
package main

import (
	"context"
	"fmt"
	"os"
	"path/filepath"

	"github.com/compose-spec/compose-go/v2/cli"
	"sigs.k8s.io/kustomize/api/krusty"
	"sigs.k8s.io/kustomize/kyaml/filesys"
)

func kustomize(dir string) error {
	k := krusty.MakeKustomizer(krusty.MakeDefaultOptions())
	resources, err := k.Run(filesys.MakeFsOnDisk(), dir)
	if err != nil {
		return err
	}
	out, err := resources.AsYaml()
	if err != nil {
		return err
	}
	_, err = os.Stdout.Write(out)
	return err
}

func compose(file string) error {
	abs, err := filepath.Abs(file)
	if err != nil {
		return err
	}
	options, err := cli.NewProjectOptions(
		[]string{abs},
		cli.WithWorkingDirectory(filepath.Dir(abs)),
		cli.WithOsEnv,
		cli.WithDotEnv,
		cli.WithName("pepnet"),
	)
	if err != nil {
		return err
	}
	project, err := options.LoadProject(context.Background())
	if err != nil {
		return err
	}
	out, err := project.MarshalYAML()
	if err != nil {
		return err
	}
	_, err = os.Stdout.Write(out)
	return err
}

func main() {
	if len(os.Args) != 3 {
		fmt.Fprintln(os.Stderr, "usage: validate kustomize DIR | validate compose FILE")
		os.Exit(2)
	}
	var err error
	switch os.Args[1] {
	case "kustomize":
		err = kustomize(os.Args[2])
	case "compose":
		err = compose(os.Args[2])
	default:
		err = fmt.Errorf("unknown check %q", os.Args[1])
	}
	if err != nil {
		fmt.Fprintf(os.Stderr, "validate %s %s: %v\n", os.Args[1], os.Args[2], err)
		os.Exit(1)
	}
}
